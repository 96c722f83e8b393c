"""Views beside the goal along the spine: why a policy settles 15-35 mm from the PSL plane.

    python docs/make_along_spine_strip.py --out docs/along_spine.png

For the first test volumes of the intra-patient split (1 mm cohort), the goal's 150 x 150
image (centre column) and the images with the probe moved along the goal image's lateral
axis (along the spine) by the given offsets, heading and tilt unchanged, the probe kept on
the skin (surface tracking, as every move does).
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--volumes", type=int, nargs="+", default=[0, 3, 6], help="test-split volume indices")
    parser.add_argument("--offsets-mm", type=float, nargs="+", default=[-35, -25, -15, 0, 15, 25, 35])
    parser.add_argument("--voxel-mm", type=float, default=1.0)
    parser.add_argument("--out", default="docs/along_spine.png")
    args = parser.parse_args()
    import gymnasium as gym
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import sono_mj  # noqa: F401  (registers the environment)
    from sono_mj.imaging import sample_image
    from sono_mj.pose import ProbePose

    env = gym.make("SonoMJ/ProbeNav-v0", setting="intra", split="test", voxel_mm=args.voxel_mm, image_shape=(150, 150), mode="test")
    base = env.unwrapped
    fig, axes = plt.subplots(len(args.volumes), len(args.offsets_mm), figsize=(1.6 * len(args.offsets_mm), 1.75 * len(args.volumes)),
                             squeeze=False)
    for row, index in enumerate(args.volumes):
        env.reset(seed=0, options={"volume_index": index})
        goal = base.task.goal.matrix
        surface = base.get_surface(index)
        for col, offset in enumerate(args.offsets_mm):
            pose = goal.copy()
            pose[:3, 3] = goal[:3, 3] + goal[:3, 1] * offset * 1e-3
            # keep the goal's height above the skin where the skin rises or falls
            pose[2, 3] += float(surface.height(pose[0, 3], pose[1, 3])) - float(surface.height(goal[0, 3], goal[1, 3]))
            image = sample_image(base.volume, ProbePose.from_matrix(pose), base.probe)
            ax = axes[row][col]
            ax.imshow(image, cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title("goal" if offset == 0 else f"{offset:+.0f} mm", fontsize=9)
            if col == 0:
                ax.set_ylabel(base.volume.name, fontsize=8)
    fig.suptitle("Views along the spine beside the PSL goal (same heading and tilt)", fontsize=10)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
