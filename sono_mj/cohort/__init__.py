"""The synthetic lumbar-spine cohort: virtual patients for training and testing.

17 subjects, 41 volumes of 3-D ultrasound of the lumbar spine (0.5 mm voxels by default),
each with its PSL goal pose, organised in the paper's intra- and inter-patient splits and
cached on disk. See docs/cohort.md.

* :func:`generate_volume` -- one volume, deterministic from (subject, scan, seed, voxel).
* :func:`build_cohort` -- write the whole cohort to the cache (reused when valid).
* :func:`load_split` -- the volumes of a split (builds on demand).
* :func:`load_extra_patients` -- fresh training patients beyond the 17 subjects.
* :func:`load_extra_scans` -- further scans of the training subjects.
* :func:`split_ids` -- which (subject, scan) pairs make a split.
"""

from sono_mj.cohort.generator import GENERATOR_VERSION, GOAL_LEVEL, GOAL_SIDE, generate_volume, make_scan
from sono_mj.cohort.splits import COHORT, SETTINGS, cohort_ids, split_ids
from sono_mj.cohort.cache import build_cohort, cache_root, cohort_dir, extra_scan_ids, load_extra_patients, load_extra_scans, load_split

__all__ = [
    "COHORT",
    "GENERATOR_VERSION",
    "GOAL_LEVEL",
    "GOAL_SIDE",
    "SETTINGS",
    "build_cohort",
    "cache_root",
    "cohort_dir",
    "cohort_ids",
    "generate_volume",
    "extra_scan_ids",
    "load_extra_patients",
    "load_extra_scans",
    "load_split",
    "make_scan",
    "split_ids",
]
