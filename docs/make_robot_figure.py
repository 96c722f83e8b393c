"""Make ``docs/robot.png``: the iiwa holding the probe on the analytic phantom (seed 0, 1 mm).

``python docs/make_robot_figure.py [--out docs/robot.png]`` (headless: EGL unless
``MUJOCO_GL`` says otherwise). The probe starts upright at the centre of the volume, 1.9 rad
of yaw, then takes three actions (slide +x', tilt +rx, slide +y' at 5 mm / 5 deg) through
the physics; the view is ``IiwaBackend.render`` (800 x 600, camera 1.5 m away, 70 deg round
from the image-plane normal, 25 deg from above): the meshed iiwa 7, probe, the patient's
skin patch (height field, translucent) set into a prone body on the bed, the current image
plane (blue) and the goal plane (green, the volume's goal, handed to the renderer only).
"""

from __future__ import annotations

import argparse
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "docs" / "robot.png"))
    parser.add_argument("--yaw", type=float, default=1.9, help="start yaw (rad); the view looks along x_P")
    args = parser.parse_args(argv)

    from sono_mj.backends import make_backend, use_headless_gl

    use_headless_gl()
    import numpy as np
    from PIL import Image

    from sono_mj.phantom import make_phantom
    from sono_mj.pose import ProbePose
    from sono_mj.surface import extract_surface
    from sono_mj.task import apply_action

    volume = make_phantom(voxel_mm=1.0, seed=0)
    surface = extract_surface(volume)
    backend = make_backend("iiwa")
    backend.camera_view = (1.5, 70.0, -25.0)
    backend.load(volume, surface)
    x, y = volume.lower[:2] + 0.5 * volume.size[:2]
    pose = ProbePose.upright(np.array([x, y, surface.height(x, y)]), args.yaw)
    result = backend.reset(pose, np.random.default_rng(0))
    for action in (0, 4, 2):
        pose, _ = apply_action(pose, action, 5e-3, np.deg2rad(5.0), surface)
        result = backend.move(pose)
        if not result.ok:
            raise SystemExit(f"move {action} failed: {result.status} {result.info.get('failure')}")
    image = backend.render(pose, volume.goal, 800, 600)
    backend.close()
    Image.fromarray(image).save(args.out)
    print(f"wrote {args.out} ({image.shape[1]} x {image.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
