"""A missing part is an error that says what to install, never a different data set or a
silently different panel (the cohort in sono_mj.env, the confidence map in eval.render)."""

from __future__ import annotations

import sys

import pytest


def test_missing_cohort_module_is_an_error_naming_what_to_install(monkeypatch):
    from sono_mj.env import ProbeNavEnv, default_volumes

    monkeypatch.setitem(sys.modules, "sono_mj.cohort", None)  # import sono_mj.cohort -> ImportError
    with pytest.raises(ImportError, match=r"sono_mj\.cohort.*pip install -e \."):
        default_volumes("intra", "train", voxel_mm=2.0)
    with pytest.raises(ImportError, match=r"pip install -e \..*volumes="):
        ProbeNavEnv(voxel_mm=2.0)


def test_given_volumes_need_no_cohort(monkeypatch):
    from sono_mj.env import ProbeNavEnv
    from sono_mj.phantom import make_phantom

    monkeypatch.setitem(sys.modules, "sono_mj.cohort", None)
    env = ProbeNavEnv(volumes=[make_phantom(voxel_mm=2.0)], image_shape=(32, 32))
    assert env.num_volumes == 1
    env.close()


def test_missing_confidence_module_is_an_error_in_the_renderer(monkeypatch):
    from eval.render import ConfidenceSource

    assert ConfidenceSource(True).kind == "sono_mj.confidence"
    monkeypatch.setitem(sys.modules, "sono_mj.confidence", None)
    with pytest.raises(ImportError, match=r"sono_mj\.confidence.*pip install -e \..*--no-confidence"):
        ConfidenceSource(True)
    off = ConfidenceSource(False)  # --no-confidence: no map, no error
    assert not off.available and off(None) == (None, None)
