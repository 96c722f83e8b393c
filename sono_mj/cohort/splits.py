"""The cohort's layout and the paper's two evaluation settings.

17 subjects, 41 volumes: 7 subjects scanned three times and 10 twice (which ones is drawn
from the seed). Settings (the paper, Sec. IV-A):

* ``"intra"`` (intra-patient): test = 8 volumes of 8 different subjects (the last scan of
  each), train = the other 33 volumes, which cover all 17 subjects;
* ``"inter"`` (inter-patient): test = all 8 volumes of 3 subjects (two scanned three
  times, one twice), train = the 33 volumes of the other 14 subjects.

No test volume is ever in its setting's training part; all of it is deterministic.
"""

from __future__ import annotations

import numpy as np

from sono_mj.exceptions import ConfigurationError

N_SUBJECTS = 17
N_VOLUMES = 41
N_TEST = 8
#: Most scans of one subject in the cohort; further scans (extra training data) start here.
MAX_SCANS = 3
SETTINGS = ("intra", "inter")
PARTS = ("train", "test", "all")

#: Summary of the default cohort.
COHORT = {"subjects": N_SUBJECTS, "volumes": N_VOLUMES, "test_volumes": N_TEST, "settings": SETTINGS}


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), 4, stream]))


def scans_per_subject(seed: int = 0) -> list[int]:
    """Number of scans of each subject 0..16 (seven 3s, ten 2s: 41 volumes)."""
    counts = np.array([MAX_SCANS] * 7 + [2] * 10)
    return _rng(seed, 0).permutation(counts).tolist()


def cohort_ids(seed: int = 0) -> list[tuple[int, int]]:
    """All (subject, scan) pairs of the cohort, sorted."""
    return [(s, k) for s, n in enumerate(scans_per_subject(seed)) for k in range(n)]


def _test_ids(setting: str, seed: int) -> list[tuple[int, int]]:
    counts = scans_per_subject(seed)
    if setting == "intra":
        subjects = sorted(_rng(seed, 1).choice(N_SUBJECTS, N_TEST, replace=False).tolist())
        return [(s, counts[s] - 1) for s in subjects]
    threes = [s for s, n in enumerate(counts) if n == 3]
    twos = [s for s, n in enumerate(counts) if n == 2]
    rng = _rng(seed, 2)
    subjects = sorted(rng.choice(threes, 2, replace=False).tolist() + rng.choice(twos, 1).tolist())
    return [(s, k) for s in subjects for k in range(counts[s])]


def split_ids(setting: str = "intra", part: str = "train", seed: int = 0) -> list[tuple[int, int]]:
    """The (subject, scan) pairs of ``part`` ("train", "test" or "all") of ``setting``."""
    if setting not in SETTINGS:
        raise ConfigurationError(f"split setting must be one of {SETTINGS}, got {setting!r}")
    if part not in PARTS:
        raise ConfigurationError(f"split part must be one of {PARTS}, got {part!r}")
    everything = cohort_ids(seed)
    if part == "all":
        return everything
    test = _test_ids(setting, seed)
    if part == "test":
        return test
    held = set(test)
    return [i for i in everything if i not in held]
