"""The paper's epsilon and learning-rate schedules at the paper's step counts."""

from __future__ import annotations

import pytest

from train.schedules import PiecewiseConstant, epsilon_at, paper_lr_schedule


def test_epsilon_linear_over_first_100k_interaction_steps() -> None:
    assert epsilon_at(0) == pytest.approx(0.5)
    assert epsilon_at(50_000) == pytest.approx(0.3)
    assert epsilon_at(100_000) == pytest.approx(0.1)
    assert epsilon_at(160_000) == pytest.approx(0.1)
    assert epsilon_at(1_600_000) == pytest.approx(0.1)


def test_learning_rate_changes_at_40k_80k_110k_training_steps() -> None:
    lr = paper_lr_schedule()
    assert [lr(s) for s in (0, 39_999)] == [0.01, 0.01]
    assert [lr(s) for s in (40_000, 79_999)] == [1e-3, 1e-3]
    assert [lr(s) for s in (80_000, 109_999)] == [5e-4, 5e-4]
    assert [lr(s) for s in (110_000, 160_000, 200_000)] == [1e-4] * 3


def test_piecewise_validation() -> None:
    with pytest.raises(ValueError):
        PiecewiseConstant((1, 2), (0.1, 0.2))
    with pytest.raises(ValueError):
        PiecewiseConstant((2, 1), (0.1, 0.2, 0.3))
