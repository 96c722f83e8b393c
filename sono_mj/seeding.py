"""The one rule by which sono-mj derives seeds.

Every reset seed of the project -- the evaluation protocol's test cases
(:func:`eval.evaluate.case_seed`) and the trainer's episodes (:func:`train.dqn.episode_seed`)
-- is ``derived_seed(*keys)``: the first 32-bit word of NumPy's ``SeedSequence(keys)``.
SeedSequence hashes the whole key tuple, so seeds of different keys are independent
streams and a seed depends on its keys only (not on how many others are drawn).
"""

from __future__ import annotations

import numpy as np


def derived_seed(*keys: int) -> int:
    """``SeedSequence(keys).generate_state(1)[0]`` for non-negative integer ``keys``."""
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0])
