"""Without numba: ``import sono_mj`` works, confidence maps fall back to SuperLU with one
warning, and the confidence tests pass on that path.

Each test runs a fresh interpreter whose ``sys.modules`` maps ``numba`` and ``llvmlite`` to
None, so that any ``import numba`` in it raises ImportError (as on a machine without them).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HIDE_NUMBA = "import sys\nfor _name in ('numba', 'llvmlite'):\n    sys.modules[_name] = None\n"
#: Modules that need numba by design: the compiled solver and the PLUS reconstruction tool.
NUMBA_MODULES = {"sono_mj.simd", "sono_mj.multifrontal", "sono_mj.confidence_kernels", "sono_mj.reconstruct",
                 "sono_mj.acquire"}  # the sweep acquisition reconstructs what it records

_IMPORTS = HIDE_NUMBA + """
import importlib, json, pathlib, warnings
import numpy as np
import sono_mj
root = pathlib.Path(sono_mj.__file__).parent
names = sorted(
    ".".join(("sono_mj",) + p.relative_to(root).with_suffix("").parts).removesuffix(".__init__")
    for p in root.rglob("*.py") if p.name != "__main__.py"
)
out = {"imported": [], "refused": {}}
for name in names:
    try:
        importlib.import_module(name)
        out["imported"].append(name)
    except ImportError as exc:
        out["refused"][name] = str(exc)
from sono_mj.confidence import ConfidenceMapSolver, confidence_map
img = np.random.default_rng(0).integers(0, 256, (40, 30)).astype(np.uint8)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    default = ConfidenceMapSolver()
    again = ConfidenceMapSolver(backend="multifrontal")
    one_off = confidence_map(img)
out["warnings"] = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
out["backends"] = [default.backend, again.backend, ConfidenceMapSolver(backend="superlu").backend]
out["same_map"] = float(np.abs(default(img) - one_off).max())
import gymnasium as gym
from sono_mj.phantom import phantom_volumes
env = gym.make("SonoMJ/ProbeNav-v0", volumes=phantom_volumes(1), confidence=True)
_, info = env.reset(seed=0)
_, _, _, _, info = env.step(0)
out["env_confidence"] = info["confidence"]
out["numba_loaded"] = sys.modules.get("numba") is not None or sys.modules.get("llvmlite") is not None
print("RESULT " + json.dumps(out))
"""


def _run(code: str, timeout: float) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("PYTEST_ADDOPTS", None)
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout)


def test_sono_mj_imports_and_falls_back_to_superlu_without_numba():
    proc = _run(_IMPORTS, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.split("RESULT ", 1)[1])
    assert set(out["refused"]) == NUMBA_MODULES, out["refused"]
    assert all("numba" in msg or "llvmlite" in msg for msg in out["refused"].values()), out["refused"]
    assert {"sono_mj", "sono_mj.confidence", "sono_mj.env", "sono_mj.task"} <= set(out["imported"])
    assert len(out["warnings"]) == 1 and "backend='superlu'" in out["warnings"][0], out["warnings"]
    assert "ImportError" in out["warnings"][0] or "ModuleNotFoundError" in out["warnings"][0]
    assert out["backends"] == ["superlu", "superlu", "superlu"]
    assert out["same_map"] == 0.0
    assert 0.0 < out["env_confidence"] < 1.0
    assert out["numba_loaded"] is False


def test_confidence_tests_pass_via_superlu_without_numba():
    """tests/test_confidence.py, MONAI comparisons included, with numba hidden: all pass
    on the superlu path; only the tests of the compiled kernels themselves skip."""
    code = HIDE_NUMBA + (
        "import pytest\n"
        "sys.exit(pytest.main(['-q', '-rs', '-p', 'no:cacheprovider', '-W', 'ignore::RuntimeWarning', "
        "'tests/test_confidence.py']))\n"
    )
    proc = _run(code, timeout=1800)
    tail = proc.stdout[-4000:] + proc.stderr[-2000:]
    assert proc.returncode == 0, tail
    assert " passed" in proc.stdout and " failed" not in proc.stdout, tail
    skipped = [line for line in proc.stdout.splitlines() if line.startswith("SKIPPED")]
    assert skipped and all("numba is not importable" in line or "PLUS volume" in line for line in skipped), skipped
