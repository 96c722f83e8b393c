"""The metrics of the paper's Table I, computed from the pose the probe actually reached.

Per episode (one test case):

* ``pose_improvement``: the mean over the episode's steps of ``delta_d + delta_theta``
  (each normalised by the step size in force and clipped to [-1, 1], exactly as the task
  computes the reward from the *achieved* poses, see :mod:`sono_mj.task`);
* ``position_error_mm`` / ``orientation_error_deg``: ``d = ||p - p_g||`` and
  ``theta = 2 arccos |<q, q_g>|`` between the final *achieved* pose and the goal, through
  :func:`sono_mj.pose.pose_errors` (the one implementation of the paper's pose errors);
* ``ssim``: structural similarity (Wang et al. 2004) between the final image and the goal
  image, :func:`skimage.metrics.structural_similarity` with the settings of the original
  SSIM: 11 x 11 Gaussian window (sigma 1.5), population covariances, data range 255. The
  evaluation measures it on 150 x 150 images (the paper's size) of the environment's
  probe, whatever size the policy observes;
* ``success``: final error below 10 mm **and** 10 deg (strictly);
* ``steps``: actions taken until the test-time termination.

Over a set of cases (a row of the table): mean and standard deviation of each column
(sample standard deviation, ``ddof=1``; 0 for a single case), the success rate as a
fraction with its 95 % Wilson score interval (``success_ci95``: with 24 cases a rate of
21 % is anything from 9 % to 40 %, so two single runs that differ by a few cases do not
differ), and the mean number of steps.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np
from skimage.metrics import structural_similarity

from sono_mj.pose import ProbePose, pose_errors
from sono_mj.task import TaskConfig

#: Columns summarised as mean +- std, in the table's order.
MEAN_STD_COLUMNS = ("pose_improvement", "position_error_mm", "orientation_error_deg", "ssim", "steps")


def image_ssim(image: np.ndarray, reference: np.ndarray, data_range: float = 255.0) -> float:
    """SSIM of two gray images of the same shape (uint8 or float on ``data_range``).

    Gaussian-weighted 11 x 11 window (sigma 1.5) and population statistics, as in the
    original definition; identical images give exactly 1.
    """
    a = np.asarray(image, dtype=np.float64)
    b = np.asarray(reference, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"SSIM needs two 2-D images of one shape, got {a.shape} and {b.shape}")
    if min(a.shape) < 7:
        raise ValueError(f"SSIM needs images of at least 7 x 7 pixels, got {a.shape}")
    value = structural_similarity(
        a, b, data_range=data_range, gaussian_weights=True, sigma=1.5, use_sample_covariance=False
    )
    return float(value)


def final_pose_errors(achieved: ProbePose, goal: ProbePose) -> tuple[float, float]:
    """(position error mm, orientation error deg) of the achieved pose to the goal."""
    d, theta = pose_errors(achieved, goal)
    return d * 1e3, float(np.rad2deg(theta))


def is_success(position_error_mm: float, orientation_error_deg: float) -> bool:
    """The paper's criterion: final error < 10 mm and < 10 deg."""
    return TaskConfig().succeeded(position_error_mm, orientation_error_deg)


@dataclass
class EpisodeMetrics:
    """The metrics of one test case (see the module docstring)."""

    volume_index: int
    volume_name: str
    case: int
    seed: int
    steps: int
    pose_improvement: float
    position_error_mm: float
    orientation_error_deg: float
    ssim: float
    success: bool
    final_event: str
    start_position_error_mm: float = float("nan")
    start_orientation_error_deg: float = float("nan")
    mean_confidence_change: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["success"] = bool(self.success)
        return data


def episode_metrics(
    *,
    step_improvements: Sequence[float],
    achieved: ProbePose,
    goal: ProbePose,
    final_image: np.ndarray,
    goal_image: np.ndarray,
    volume_index: int = 0,
    volume_name: str = "",
    case: int = 0,
    seed: int = 0,
    final_event: str = "",
    start: ProbePose | None = None,
    confidence_changes: Sequence[float] | None = None,
) -> EpisodeMetrics:
    """Metrics of one finished episode.

    Args:
        step_improvements: ``delta_d + delta_theta`` of every step taken.
        achieved: the final pose the probe reached (the robot's achieved pose).
        goal: the goal pose.
        final_image, goal_image: the image at ``achieved`` and at ``goal``.
        start: the start pose, to report the initial errors.
        confidence_changes: ``delta_c`` of every step (when the confidence was computed).
    """
    steps = len(step_improvements)
    d_mm, t_deg = final_pose_errors(achieved, goal)
    d0, t0 = final_pose_errors(start, goal) if start is not None else (float("nan"), float("nan"))
    mean_c = float(np.mean(confidence_changes)) if confidence_changes else None
    return EpisodeMetrics(
        volume_index=int(volume_index),
        volume_name=str(volume_name),
        case=int(case),
        seed=int(seed),
        steps=int(steps),
        pose_improvement=float(np.mean(step_improvements)) if steps else 0.0,
        position_error_mm=d_mm,
        orientation_error_deg=t_deg,
        ssim=image_ssim(final_image, goal_image),
        success=is_success(d_mm, t_deg),
        final_event=str(final_event),
        start_position_error_mm=d0,
        start_orientation_error_deg=t0,
        mean_confidence_change=mean_c,
    )


def mean_std(values: Iterable[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (``ddof=1``; 0 for fewer than two values)."""
    v = np.asarray(list(values), dtype=float)
    if v.size == 0:
        return float("nan"), float("nan")
    std = float(np.std(v, ddof=1)) if v.size > 1 else 0.0
    return float(np.mean(v)), std


def success_interval(successes: int, cases: int, confidence: float = 0.95) -> list[float]:
    """Wilson score interval of a success rate ``successes / cases`` (Wilson 1927):
    ``(p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)``, by scipy."""
    from scipy.stats import binomtest

    ci = binomtest(int(successes), int(cases)).proportion_ci(confidence_level=confidence, method="wilson")
    return [float(ci.low), float(ci.high)]


def summarise(cases: Sequence[EpisodeMetrics]) -> dict[str, Any]:
    """One row of the table: ``{column: {"mean", "std"}}``, ``success_rate``, counts."""
    if not cases:
        raise ValueError("cannot summarise an empty set of cases")
    row: dict[str, Any] = {}
    for column in MEAN_STD_COLUMNS:
        mean, std = mean_std(getattr(c, column) for c in cases)
        row[column] = {"mean": mean, "std": std}
    successes = sum(bool(c.success) for c in cases)
    row["success_rate"] = successes / len(cases)
    row["success_ci95"] = success_interval(successes, len(cases))
    row["successes"] = successes
    row["cases"] = len(cases)
    changes = [c.mean_confidence_change for c in cases if c.mean_confidence_change is not None]
    if changes:
        mean, std = mean_std(changes)
        row["confidence_change"] = {"mean": mean, "std": std}
    events: dict[str, int] = {}
    for c in cases:
        events[c.final_event] = events.get(c.final_event, 0) + 1
    row["final_events"] = events
    return row
