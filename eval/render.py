"""Render one navigation episode headless: the panels of the paper's Fig. 5 per step.

Usage::

    python -m eval.render --policy expert --out rollout.mp4 --gif --sheet sheet.png
    python -m eval.render --checkpoint runs/intra-none-conf-quick-s0 --robot iiwa --out rollout.mp4

Every step (and the start) becomes one frame (see :mod:`eval.panels`): the 3-D view (the
MuJoCo scene with ``--robot iiwa``, a matplotlib plot of skin, planes and probe
otherwise), the current image with the step's ``delta d + delta theta`` and ``delta c``
(green positive, red negative), the goal image, the confidence map with its ROI and
mean, the top-view trajectory with the goal as a red star, and a read-out of the
errors. Output: an mp4 (H.264 through imageio-ffmpeg) or, for ``--out x.gif``, a GIF;
``--gif`` adds a (smaller) GIF beside the video, ``--sheet`` a PNG contact sheet of
evenly spaced steps.

Nothing needs a display: matplotlib draws with Agg, MuJoCo renders off-screen with
``MUJOCO_GL=egl`` and falls back to ``osmesa`` (chosen before MuJoCo is imported, by
trying each in a subprocess, unless ``MUJOCO_GL`` is already set). The episode is test
case ``--case`` on test volume ``--volume-index`` of the evaluation protocol
(:mod:`eval.evaluate`), so a rendered rollout is one row entry of the table.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from sono_mj.confidence import roi_slices

#: Off-screen OpenGL back-ends MuJoCo may use, in order of preference.
GL_BACKENDS = ("egl", "osmesa")


def _gl_works(backend: str, timeout: float = 60.0) -> bool:
    code = "import mujoco; c = mujoco.GLContext(16, 16); c.make_current(); c.free()"
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=timeout)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return result.returncode == 0


def configure_gl(backends: Sequence[str] = GL_BACKENDS) -> str | None:
    """Choose MuJoCo's off-screen GL back-end: ``MUJOCO_GL`` if set, else the first of
    ``backends`` that can create a context (tried in a subprocess). Must run before
    ``mujoco`` is imported; returns the back-end in use (None if none works or MuJoCo is
    already imported with its own choice)."""
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if "mujoco" in sys.modules:
        return None
    for backend in backends:
        if _gl_works(backend):
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            return backend
    return None


class ConfidenceSource:
    """Confidence maps for the panel (:mod:`sono_mj.confidence`); ``enabled=False``: none.
    A confidence module that cannot be imported is an error naming what to install."""

    def __init__(self, enabled: bool = True) -> None:
        self.kind = "none"
        self._solver: Callable[[np.ndarray], np.ndarray] | None = None
        self._roi: Callable[[tuple[int, int]], tuple[slice, slice]] = roi_slices  # the one ROI rule
        if not enabled:
            return
        try:
            from sono_mj.confidence import ConfidenceMapSolver
        except ImportError as err:
            raise ImportError(
                f"the confidence panel needs sono_mj.confidence, which cannot be imported: {err}. Install sono-mj "
                f"with its dependencies (pip install -e . in the repository, which installs "
                f"{err.name or 'the missing module'}), or render with --no-confidence"
            ) from err
        self._solver = ConfidenceMapSolver()
        self.kind = "sono_mj.confidence"

    @property
    def available(self) -> bool:
        return self._solver is not None

    def roi(self, shape: tuple[int, int]) -> tuple[slice, slice]:
        return self._roi(tuple(shape))

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray | None, float | None]:
        """``(map, ROI mean)``, or ``(None, None)`` without a solver."""
        if self._solver is None:
            return None, None
        cmap = np.asarray(self._solver(image), dtype=np.float64)
        rs, cs = self.roi(cmap.shape)
        return cmap, float(cmap[rs, cs].mean())


def resize_frame(frame: np.ndarray, width: int) -> np.ndarray:
    """Resize an RGB frame to ``width`` (keeping the aspect ratio, even height)."""
    from PIL import Image

    h, w = frame.shape[:2]
    if w == width:
        return frame
    height = max(2, int(round(h * width / w / 2)) * 2)
    return np.asarray(Image.fromarray(frame).resize((width, height), Image.LANCZOS))


@dataclass
class RolloutRecord:
    """What :func:`record_rollout` produced."""

    frames: int
    metrics: Any
    kept: list[np.ndarray] = field(default_factory=list)  # downscaled frames (GIF / sheet)
    seconds_per_frame: float = float("nan")  # panel drawing + confidence + rasterising
    scene: str = "matplotlib"
    confidence: str = "none"
    frame_size: tuple[int, int] = (0, 0)  # (width, height)
    boxes: dict[str, tuple[int, int, int, int]] = field(default_factory=dict)  # panel pixel boxes (r0, r1, c0, c1)


def record_rollout(
    env: Any,
    policy: Any,
    case: Any,
    on_frame: Callable[[np.ndarray], None] | None = None,
    size: tuple[int, int] = (1280, 720),
    scene: str = "auto",
    confidence: bool = True,
    keep_width: int | None = 640,
    progress: bool = True,
    title: str = "",
) -> RolloutRecord:
    """Run test case ``case`` with ``policy`` and draw every step.

    Args:
        env: a ``SonoMJ/ProbeNav-v0`` environment (test mode).
        policy: an :class:`eval.policy.EvalPolicy`.
        case: an :class:`eval.evaluate.TestCase`.
        on_frame: receives each full-size RGB frame (e.g. a video writer).
        size: frame ``(width, height)``.
        scene: ``"auto"`` (the backend's MuJoCo view when it renders one, else matplotlib),
            ``"matplotlib"`` or ``"backend"``.
        confidence: draw the confidence map (:mod:`sono_mj.confidence`).
        keep_width: keep a copy of every frame at this width (None: keep none).
    """
    from tqdm.auto import tqdm

    from eval.evaluate import run_episode
    from eval.panels import RolloutFigure, StepView

    base = env.unwrapped
    conf = ConfidenceSource(confidence)
    state: dict[str, Any] = {"figure": None, "trajectory": [], "prev_c": None, "frames": 0, "draw": 0.0}
    kept: list[np.ndarray] = []
    bar = tqdm(total=base.task_config.max_steps + 1, desc="rendering", unit="frame", disable=not progress, file=sys.stderr)
    used_scene = {"kind": "matplotlib"}

    def backend_view(width: int, height: int) -> np.ndarray | None:
        task = base.task
        try:
            return base.backend.render(task.commanded if task else None, base.volume.goal, width, height)
        except Exception as err:  # noqa: BLE001  (a failing GL context must not kill the rollout)
            print(f"backend render failed ({err}); using the matplotlib 3-D view", file=sys.stderr)
            return None

    def on_step(env_: Any, obs: np.ndarray, info: dict[str, Any], action: int | None) -> None:
        t0 = time.perf_counter()
        from sono_mj.pose import ProbePose

        achieved = ProbePose.from_matrix(info["probe_pose"])
        goal = ProbePose.from_matrix(info["goal_pose"])
        if state["figure"] is None:
            surface = base.get_surface(base.volume_index)
            kind = scene
            probe_scene = None
            if scene in ("auto", "backend"):
                probe_scene = backend_view(64, 48)
                kind = "backend" if probe_scene is not None else "matplotlib"
                if scene == "backend" and probe_scene is None:
                    print("the backend renders no scene (robot='none'?); using the matplotlib 3-D view", file=sys.stderr)
            used_scene["kind"] = kind
            state["figure"] = RolloutFigure(
                (surface.xs, surface.ys, surface.heights),
                goal_image=base.goal_image(),
                probe=base.probe,
                bounds=(base.volume.lower, base.volume.upper),
                goal=goal,
                footprint=surface.footprint,
                roi=conf.roi(base.image.shape) if conf.available else None,
                size=size,
                scene=kind,
                title=title,
            )
        fig = state["figure"]
        state["trajectory"].append(achieved.position)
        cmap, c = conf(base.image)
        dc = None if c is None or state["prev_c"] is None else c - state["prev_c"]
        state["prev_c"] = c
        scene_rgb = None
        if fig.scene_kind == "backend":
            r0, r1, c0, c1 = fig.panel_box("scene")
            scene_rgb = backend_view(max(64, c1 - c0), max(48, r1 - r0))
        extra = {}
        for key, label, fmt in (("contact_force", "force", "{:.1f} N"), ("tracking_error_mm", "track err", "{:.2f} mm")):
            value = info.get(key)
            if value is not None and np.ndim(value) == 0:
                extra[label] = fmt.format(float(value))
        q = getattr(policy, "last_q", None)  # a Q-network policy: the values behind this step's action
        if action is not None and q is not None:
            extra["Q"] = f"{float(np.max(q)):+.2f} (2nd {float(np.sort(q)[-2]):+.2f})"
        view = StepView(
            step=int(info.get("step", 0)),
            image=base.image,
            achieved=achieved,
            goal=goal,
            trajectory=np.array(state["trajectory"]),
            action=action,
            event=str(info.get("event", "")),
            pose_improvement=None if action is None else float(info["delta_d"]) + float(info["delta_theta"]),
            confidence_map=cmap,
            confidence=c,
            confidence_change=dc,
            position_error_mm=float(info["position_error_mm"]),
            orientation_error_deg=float(info["orientation_error_deg"]),
            step_size_mm=float(info["step_size_mm"]),
            step_size_deg=float(info["step_size_deg"]),
            tilt_deg=float(info["tilt_deg"]),
            scene=scene_rgb,
            extra=extra,
        )
        fig.update(view)
        frame = fig.render()
        state["draw"] += time.perf_counter() - t0
        state["frames"] += 1
        if on_frame is not None:
            on_frame(frame)
        if keep_width:
            kept.append(resize_frame(frame, keep_width))
        bar.update(1)

    try:
        metrics = run_episode(env, policy, case, on_step=on_step)
    finally:
        bar.close()
        if state["figure"] is not None:
            state["figure"].close()
    n = state["frames"]
    boxes = {}
    if state["figure"] is not None:
        boxes = {name: state["figure"].panel_box(name) for name in ("scene", "top", "image", "goal", "confidence")}
    return RolloutRecord(
        frames=n,
        metrics=metrics,
        kept=kept,
        seconds_per_frame=state["draw"] / max(n, 1),
        scene=used_scene["kind"],
        confidence=conf.kind,
        frame_size=(int(size[0]), int(size[1])),
        boxes=boxes,
    )


class VideoWriter:
    """H.264 mp4 through imageio-ffmpeg (frame sizes must be multiples of 16)."""

    def __init__(self, path: str | Path, fps: float = 4.0) -> None:
        import imageio.v2 as imageio

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = imageio.get_writer(str(self.path), format="FFMPEG", mode="I", fps=fps, codec="libx264",
                                          quality=8, pixelformat="yuv420p", macro_block_size=16)

    def __call__(self, frame: np.ndarray) -> None:
        self._writer.append_data(frame)

    def close(self) -> None:
        self._writer.close()


def write_gif(path: str | Path, frames: Sequence[np.ndarray], fps: float = 4.0, hold_last_s: float = 1.5,
              every: int = 1, width: int | None = None, colors: int = 128) -> Path:
    """An endlessly looping GIF of ``frames`` (every ``every``-th, always the last),
    the last frame held ``hold_last_s`` seconds; palette quantised to ``colors``."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    idx = list(range(0, len(frames), max(1, every)))
    if idx[-1] != len(frames) - 1:
        idx.append(len(frames) - 1)
    images = []
    for i in idx:
        f = frames[i] if width is None else resize_frame(frames[i], width)
        images.append(Image.fromarray(f).quantize(colors=colors, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE))
    duration = [int(round(1000 * max(1, every) / fps))] * len(images)
    duration[-1] = int(round(1000 * hold_last_s))
    images[0].save(path, save_all=True, append_images=images[1:], duration=duration, loop=0, optimize=True, disposal=1)
    return path


def write_sheet(path: str | Path, frames: Sequence[np.ndarray], count: int = 6, columns: int = 3,
                width: int | None = None) -> Path:
    """A PNG contact sheet of ``count`` evenly spaced frames (first and last included),
    each resized to ``width`` pixels (None: as given)."""
    import imageio.v3 as iio

    from eval.panels import contact_sheet, select_frames

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    chosen = [frames[i] if width is None else resize_frame(frames[i], width) for i in select_frames(count, len(frames))]
    iio.imwrite(path, contact_sheet(chosen, columns=columns))
    return path


# -- command line -------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m eval.render", description=__doc__.split("\n\n")[0])
    who = parser.add_mutually_exclusive_group()
    who.add_argument("--checkpoint", metavar="PATH", help="a training checkpoint / run directory (greedy policy)")
    who.add_argument("--policy", choices=("expert", "random"), help="a baseline (default: expert)")
    parser.add_argument("--out", default="rollout.mp4", help="the video (.mp4, or .gif for a GIF only)")
    parser.add_argument("--gif", nargs="?", const="", default=None, metavar="PATH",
                        help="also write a GIF (default path: --out with .gif)")
    parser.add_argument("--sheet", default=None, metavar="PATH", help="also write a PNG contact sheet")
    parser.add_argument("--sheet-frames", type=int, default=6)
    parser.add_argument("--sheet-columns", type=int, default=3)
    parser.add_argument("--sheet-width", type=int, default=640, help="width of each frame on the sheet")
    parser.add_argument("--setting", default="intra", choices=("intra", "inter"))
    parser.add_argument("--robot", default="none", choices=("none", "iiwa", "iiwa-kinematic"))
    parser.add_argument("--scene", default="auto", choices=("auto", "matplotlib", "backend"),
                        help="3-D panel: the backend's MuJoCo view (auto with a robot) or matplotlib's")
    parser.add_argument("--seed", type=int, default=0, help="protocol seed of the start poses")
    parser.add_argument("--volume-index", type=int, default=0, help="test volume")
    from eval.evaluate import add_data_arguments

    add_data_arguments(parser)
    parser.add_argument("--case", type=int, default=0, help="start pose number on that volume")
    parser.add_argument("--max-steps", type=int, default=120)
    parser.add_argument("--voxel-mm", type=float, default=0.5)
    parser.add_argument("--size", type=int, nargs=2, default=(1280, 720), metavar=("W", "H"))
    parser.add_argument("--fps", type=float, default=4.0)
    parser.add_argument("--gif-width", type=int, default=640)
    parser.add_argument("--gif-every", type=int, default=1, help="keep every n-th frame in the GIF")
    parser.add_argument("--gif-colors", type=int, default=128)
    parser.add_argument("--no-confidence", action="store_true", help="skip the confidence maps")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads for the Q-network (0: torch's default)")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    gl = configure_gl() if args.robot != "none" else os.environ.get("MUJOCO_GL")
    from eval.evaluate import TestCase, case_seed, data_from_arguments, data_source, make_env
    from eval.policy import load_checkpoint_policy, make_baseline

    if args.checkpoint:
        policy = load_checkpoint_policy(args.checkpoint, device=args.device, threads=args.threads or None)
    else:
        policy = make_baseline(args.policy or "expert")
    volumes = data_from_arguments(args)
    env = make_env(args.setting, args.robot, volumes, args.voxel_mm, args.max_steps, **policy.env_kwargs)
    data = data_source(env, volumes)
    case = TestCase(args.volume_index, args.case, case_seed(args.seed, args.volume_index, args.case))
    out = Path(args.out)
    as_gif = out.suffix.lower() == ".gif"
    video = None if as_gif else VideoWriter(out, fps=args.fps)
    title = (f"{policy.label} | {args.setting}-patient test volume {args.volume_index} "
             f"({env.unwrapped.get_volume(args.volume_index).name}), case {args.case} | robot: {args.robot}")
    keep_width = min(args.size[0], max(args.gif_width, args.sheet_width))
    t0 = time.perf_counter()
    from sono_mj.exceptions import SonoMJError

    try:
        record = record_rollout(env, policy, case, on_frame=video, size=tuple(args.size), scene=args.scene,
                                confidence=not args.no_confidence, keep_width=keep_width,
                                progress=not args.no_progress, title=title)
    except SonoMJError as err:
        print(f"cannot render this case: {err}", file=sys.stderr)
        return 1
    finally:
        if video is not None:
            video.close()
        env.close()
    wall = time.perf_counter() - t0
    written = [] if as_gif else [out]
    if as_gif or args.gif is not None:
        gif_path = out if as_gif else (Path(args.gif) if args.gif else out.with_suffix(".gif"))
        written.append(write_gif(gif_path, record.kept, fps=args.fps, every=args.gif_every, width=args.gif_width,
                                 colors=args.gif_colors))
    if args.sheet:
        written.append(write_sheet(args.sheet, record.kept, count=args.sheet_frames, columns=args.sheet_columns,
                                   width=args.sheet_width))
    m = record.metrics
    print(
        f"{policy.label}: {m.steps} steps, final error {m.position_error_mm:.2f} mm / {m.orientation_error_deg:.2f} deg, "
        f"SSIM {m.ssim:.3f}, success {m.success}, end: {m.final_event}\n"
        f"{record.frames} frames of {record.frame_size[0]} x {record.frame_size[1]}, {record.seconds_per_frame * 1e3:.0f} ms "
        f"drawing per frame, {wall:.1f} s in all; 3-D panel: {record.scene}; confidence: {record.confidence}; "
        f"GL: {gl or 'not used'}; data: {data}"
    )
    for path in written:
        print(f"wrote {path} ({Path(path).stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
