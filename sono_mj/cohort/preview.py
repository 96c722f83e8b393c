"""Preview figure of the cohort: for a few subjects, the goal (PSL) image, an image 15 mm
lateral of it, a transverse image at the goal level and slices of the volume."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sono_mj.cohort.generator import generate_volume
from sono_mj.imaging import LinearProbe, sample_image
from sono_mj.pose import ProbePose
from sono_mj.surface import extract_surface
from sono_mj.volume import Volume

MM = 1e-3


def lateral_pose(volume: Volume, offset: float) -> ProbePose:
    """The goal moved ``offset`` (m) further from the midline along x_P, back on the skin."""
    goal = volume.goal
    target = np.asarray(volume.metadata.get("goal_target_m", goal.position))
    x_p = goal.x_axis.copy()
    x_p[2] = 0.0
    x_p /= np.linalg.norm(x_p)
    away = -np.sign(x_p @ (target - goal.position)) or 1.0  # the tilt points towards the midline
    p = goal.position + away * offset * x_p
    surface = extract_surface(volume)
    p[2] = float(surface.height(p[0], p[1]))
    return ProbePose(p, goal.rotation)


def transverse_pose(volume: Volume) -> ProbePose:
    """Upright probe over the midline at the goal level, array across the spine (x)."""
    goal = volume.goal
    target = np.asarray(volume.metadata.get("goal_target_m", goal.position))
    # the midline lies about 2 x the lamina offset medial of the goal point
    x_p = goal.x_axis.copy()
    x_p[2] = 0.0
    x_p /= np.linalg.norm(x_p)
    toward = np.sign(x_p @ (target - goal.position)) or 1.0
    p = target + toward * 10.0 * MM * x_p
    surface = extract_surface(volume)
    p = np.array([p[0], p[1], float(surface.height(p[0], p[1]))])
    yaw = np.arctan2(goal.y_axis[0], -goal.y_axis[1])
    return ProbePose.upright(p, yaw + np.pi / 2)


def preview_figure(
    out: str | Path = "docs/cohort_preview.png",
    subjects: tuple[int, ...] = (0, 5, 10, 15),
    seed: int = 0,
    voxel_mm: float = 0.5,
    dpi: int = 72,
) -> Path:
    """Write the preview PNG and return its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    probe = LinearProbe()
    titles = ["goal: PSL", "15 mm lateral", "transverse at goal level", "volume: sagittal through the target", "volume: transverse at the target"]
    fig, axes = plt.subplots(len(subjects), len(titles), figsize=(3.0 * len(titles), 3.0 * len(subjects)), squeeze=False)
    for row, subject in enumerate(subjects):
        vol = generate_volume(subject, 0, seed=seed, voxel_mm=voxel_mm)
        images = [
            sample_image(vol, vol.goal, probe),
            sample_image(vol, lateral_pose(vol, 15 * MM), probe),
            sample_image(vol, transverse_pose(vol), probe),
        ]
        target = np.asarray(vol.metadata["goal_target_m"])
        gi, gj, _ = np.rint(vol.index_from_world(target)).astype(int)  # slices through the lamina point
        sag = vol.data[gi, :, :].T[::-1]  # rows: z from top, columns: y
        tra = vol.data[:, gj, :].T[::-1]  # columns: x
        ext_s = [vol.lower[1] * 1e3, vol.upper[1] * 1e3, vol.lower[2] * 1e3, vol.upper[2] * 1e3]
        ext_t = [vol.lower[0] * 1e3, vol.upper[0] * 1e3, vol.lower[2] * 1e3, vol.upper[2] * 1e3]
        for col, img in enumerate(images):
            ax = axes[row, col]
            ax.imshow(img, cmap="gray", vmin=0, vmax=255, extent=[-40, 40, 80, 0])
            ax.set_xlabel("y_P (mm)" if col < 2 else "x (mm)", fontsize=7)
        axes[row, 3].imshow(sag[:, ::-1], cmap="gray", vmin=0, vmax=255, extent=[ext_s[1], ext_s[0], ext_s[2], ext_s[3]])
        axes[row, 3].plot([vol.goal.position[1] * 1e3, target[1] * 1e3], [vol.goal.position[2] * 1e3, target[2] * 1e3], "r-", lw=0.8)
        axes[row, 3].set_xlabel("y (mm, cranial left)", fontsize=7)
        axes[row, 4].imshow(tra, cmap="gray", vmin=0, vmax=255, extent=ext_t)
        axes[row, 4].plot([vol.goal.position[0] * 1e3, target[0] * 1e3], [vol.goal.position[2] * 1e3, target[2] * 1e3], "r-", lw=0.8)
        axes[row, 4].set_xlabel("x (mm, patient's left on the left)", fontsize=7)
        p = vol.metadata["subject_params"]
        axes[row, 0].set_ylabel(f"subject {subject}\nBMI {p['bmi']:.0f}, lordosis {p['lordosis_deg']:.0f} deg\ndepth (mm)", fontsize=8)
        for col in range(len(titles)):
            axes[row, col].tick_params(labelsize=6)
            if row == 0:
                axes[row, col].set_title(titles[col], fontsize=9)
    fig.suptitle(f"sono-mj synthetic lumbar cohort (seed {seed}, {voxel_mm:g} mm voxels, goal {vol.metadata['level']} {vol.metadata['side']})", fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
