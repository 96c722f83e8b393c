"""Shared fixtures: the analytic phantom and the real PLUS volume."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sono_mj.phantom import make_phantom
from sono_mj.volume import Volume

PLUS_PATH = Path(__file__).resolve().parents[1] / "data" / "plus_spine_phantom" / "SpinePhantomFreehandReconstructed.mha"


@pytest.fixture
def one_torch_thread():
    """torch on one thread for the test (tiny networks: far less CPU on a busy machine;
    the thread count is process-wide, so it is restored afterwards)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def phantom() -> Volume:
    return make_phantom(voxel_mm=1.0, seed=0)


@pytest.fixture(scope="session")
def plus_path() -> Path:
    if not PLUS_PATH.exists():
        pytest.skip(f"real PLUS volume not found at {PLUS_PATH}")
    return PLUS_PATH


def linear_volume(coeffs=(1000.0, 500.0, 2000.0), offset=20.0, shape=(40, 50, 30), spacing=1e-3, origin=(0.01, -0.02, 0.005)) -> Volume:
    """Gray = offset + a x + b y + c z (x, y, z in metres): trilinear interpolation is exact."""
    origin = np.asarray(origin)
    idx = np.indices(shape).astype(float)
    world = origin[:, None, None, None] + spacing * idx
    data = offset + sum(c * w for c, w in zip(coeffs, world))
    return Volume(data=data.astype(np.float64), spacing=np.full(3, spacing), origin=origin, name="linear")
