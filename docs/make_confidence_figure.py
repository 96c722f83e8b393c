"""Make ``docs/confidence.png``: PLUS spine-phantom slices, their confidence maps and the ROI.

``python docs/make_confidence_figure.py [--out docs/confidence.png]``. Needs the PLUS
volume at ``../shared/data/plus_spine_phantom/`` (relative to the repository root).
Slices are taken with a 50 mm x 50 mm linear probe (150 x 150 px; the volume is only
73 x 53 x 51 mm, so the default 80 mm probe sees mostly empty space), upright at the
surface, at a few positions over the middle of the volume; the fourth column is the
default 80 mm probe, whose image is partly outside the volume (zeros); the last is the
PSL goal image of synthetic-cohort subject 0 (1 mm voxels), for comparison.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PLUS = ROOT.parent / "shared" / "data" / "plus_spine_phantom" / "SpinePhantomFreehandReconstructed.mha"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "docs" / "confidence.png"))
    args = parser.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    import sono_mj
    from sono_mj.confidence import ConfidenceMapSolver, roi_slices

    volume = sono_mj.load_volume(PLUS, up="-z")
    surface = sono_mj.extract_surface(volume)
    lo = volume.origin
    hi = volume.origin + (np.array(volume.data.shape) - 1) * volume.spacing
    small = sono_mj.LinearProbe(width=0.05, depth=0.05)
    views = [
        (0.5, 0.5, 90.0, small, "50 mm probe, centre, yaw 90"),
        (0.5, 0.3, 90.0, small, "50 mm probe, y 30 %, yaw 90"),
        (0.5, 0.5, 0.0, small, "50 mm probe, centre, yaw 0"),
        (0.5, 0.5, 90.0, None, "default 80 mm probe, centre"),
        (None, None, None, None, "synthetic cohort, subject 0, PSL goal"),
    ]
    solver = ConfidenceMapSolver()
    fig, axes = plt.subplots(2, len(views), figsize=(3.2 * len(views), 6.6), constrained_layout=True)
    for k, (fx, fy, yaw, probe, label) in enumerate(views):
        if fx is None:
            from sono_mj.cohort import generate_volume

            case = generate_volume(0, 0, voxel_mm=1.0)
            img = sono_mj.sample_image(case, case.goal)
        else:
            x = lo[0] + fx * (hi[0] - lo[0])
            y = lo[1] + fy * (hi[1] - lo[1])
            pose = sono_mj.ProbePose.upright(np.array([x, y, surface.height(x, y)]), np.deg2rad(yaw))
            img = sono_mj.sample_image(volume, pose, probe)
        cmap = solver(img)
        rs, cs = roi_slices(img.shape)
        c_t = float(cmap[rs, cs].mean())
        axes[0, k].imshow(img, cmap="gray", vmin=0, vmax=255)
        axes[0, k].set_title(label, fontsize=9)
        im = axes[1, k].imshow(cmap, cmap="viridis", vmin=0, vmax=1)
        axes[1, k].set_title(f"confidence, ROI mean c_t = {c_t:.3f}", fontsize=9)
        for ax in axes[:, k]:
            ax.add_patch(
                Rectangle((cs.start - 0.5, rs.start - 0.5), cs.stop - cs.start, rs.stop - rs.start,
                          fill=False, edgecolor="red", linewidth=1.2)
            )
            ax.set_xticks([])
            ax.set_yticks([])
    fig.colorbar(im, ax=axes[1, :], shrink=0.8, label="confidence")
    fig.suptitle("Karamalis confidence maps (alpha 2, beta 90, gamma 0.05) of PLUS spine-phantom slices and a cohort image; "
                 "red: the 110 x 90 px ROI", fontsize=10)
    fig.savefig(args.out, dpi=90)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
