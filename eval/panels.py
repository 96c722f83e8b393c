"""The panels of the paper's Fig. 5, drawn headless (matplotlib Agg, no display).

One :class:`RolloutFigure` is built per episode and updated in place every step (the
artists are created once, only their data change), then rasterised to an RGB frame:

====================  ===========================  ======================
3-D view              current image                goal image
top-view trajectory   confidence map + ROI         step read-out
====================  ===========================  ======================

* **3-D view** -- with ``robot="none"`` (no MuJoCo scene) a matplotlib 3-D plot in the
  paper's style: the patient surface (salmon), the current image plane (green), the goal
  plane (blue), the current probe (magenta body with its axes) and the goal probe, and the
  trajectory of the probe on the skin. With the robot it shows the MuJoCo scene the
  backend renders (arm, probe, patient, current and goal planes).
* **current image** -- with the step's pose improvement ``delta d + delta theta`` and
  confidence change ``delta c`` in green (positive) or red (negative).
* **confidence map** -- the random-walk confidence of the current image
  (:mod:`sono_mj.confidence`), the ROI (yellow rectangle) and its mean ``c``.
* **top-view trajectory** -- the probe's path on the xy plane (green) over the skin
  height map, the goal as a red star.

World coordinates are shown in millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from sono_mj.imaging import ProbeGeometry, pixel_positions
from sono_mj.pose import ProbePose
from sono_mj.task import ACTION_NAMES, TaskConfig

#: Colours (RGB in [0, 1]).
SKIN = (0.98, 0.55, 0.45)  # salmon, as in the paper
CURRENT_PLANE = (0.10, 0.75, 0.20)
GOAL_PLANE = (0.15, 0.35, 0.95)
PROBE = (0.85, 0.0, 0.85)  # the current probe's body: a colour nothing else uses
GOAL_PROBE = (0.05, 0.15, 0.55)
POSITIVE = (0.0, 0.62, 0.0)
NEGATIVE = (0.85, 0.0, 0.0)
NEUTRAL = (0.35, 0.35, 0.35)

#: Length of the drawn probe body above the skin (m).
PROBE_BODY = 0.035


def signed_colour(value: float | None, tol: float = 1e-9) -> tuple[float, float, float]:
    """Green for a positive value, red for a negative one, gray for zero / unknown."""
    if value is None or not np.isfinite(value) or abs(value) <= tol:
        return NEUTRAL
    return POSITIVE if value > 0 else NEGATIVE


def plane_outline(pose: ProbePose, probe: ProbeGeometry) -> np.ndarray:
    """World corners ``(n, 3)`` (m) of the image plane's outline (a rectangle for the
    linear probe, a fan for the convex one)."""
    pts = pixel_positions(pose, probe)  # (h, w, 3)
    outline = np.concatenate([pts[0, :], pts[:, -1], pts[-1, ::-1], pts[::-1, 0]], axis=0)
    step = max(1, len(outline) // 64)
    return outline[::step]


@dataclass
class StepView:
    """Everything one frame shows."""

    step: int
    image: np.ndarray
    achieved: ProbePose
    goal: ProbePose
    trajectory: np.ndarray  # (n, 3) achieved positions so far (m)
    action: int | None = None
    event: str = "reset"
    pose_improvement: float | None = None
    confidence_map: np.ndarray | None = None
    confidence: float | None = None
    confidence_change: float | None = None
    position_error_mm: float = float("nan")
    orientation_error_deg: float = float("nan")
    step_size_mm: float = float("nan")
    step_size_deg: float = float("nan")
    tilt_deg: float = float("nan")
    scene: np.ndarray | None = None  # an RGB view from the backend (robot)
    extra: dict[str, Any] | None = None


class RolloutFigure:
    """The Fig. 5 layout for one episode, re-drawn in place for every step.

    Args:
        surface_xyz: ``(xs, ys, z)`` of the skin (m), :meth:`SurfaceMap.heightmap`.
        footprint: ``(len(xs), len(ys))`` bool, where the patient is (None: everywhere).
        goal_image: the image at the goal pose.
        probe: the probe geometry (for the image-plane outlines).
        bounds: ``(lower, upper)`` corners of the volume (m).
        roi: ``(row slice, column slice)`` of the confidence ROI, or None.
        size: frame size ``(width, height)`` in pixels.
        scene: ``"matplotlib"`` (own 3-D view) or ``"backend"`` (an image per step).
        title: a line at the top of the frame.
    """

    def __init__(
        self,
        surface_xyz: tuple[np.ndarray, np.ndarray, np.ndarray],
        goal_image: np.ndarray,
        probe: ProbeGeometry,
        bounds: tuple[np.ndarray, np.ndarray],
        goal: ProbePose,
        footprint: np.ndarray | None = None,
        roi: tuple[slice, slice] | None = None,
        size: tuple[int, int] = (1280, 720),
        scene: str = "matplotlib",
        title: str = "",
    ) -> None:
        if scene not in ("matplotlib", "backend"):
            raise ValueError(f"scene must be 'matplotlib' or 'backend', got {scene!r}")
        width, height = int(size[0]), int(size[1])
        if width < 320 or height < 180:
            raise ValueError(f"frame size must be at least 320 x 180, got {width} x {height}")
        self.size = (width, height)
        self.probe = probe
        self.goal = goal
        self.scene_kind = scene
        self.roi = roi
        dpi = 100.0
        self.fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor="white")
        self.canvas = FigureCanvasAgg(self.fig)
        self._scale = height / 720.0
        fs = max(6.0, 9.0 * self._scale)
        self._fs = fs
        gs = self.fig.add_gridspec(2, 3, width_ratios=[1.75, 1.0, 1.0], height_ratios=[1.3, 1.0],
                                   left=0.035, right=0.96, bottom=0.07, top=0.93, wspace=0.14, hspace=0.3)
        self.title = self.fig.suptitle(title, fontsize=fs * 1.15, y=0.985)
        xs, ys, zs = surface_xyz
        lower, upper = (np.asarray(b, dtype=float) for b in bounds)
        self._build_scene(gs[0, 0], xs, ys, zs, footprint, lower, upper)
        self._build_top_view(gs[1, 0], xs, ys, zs, footprint)
        self._build_images(gs, goal_image)
        self._build_readout(gs[1, 2])

    # -- construction -----------------------------------------------------------------
    def _build_scene(self, cell: Any, xs: np.ndarray, ys: np.ndarray, zs: np.ndarray, footprint: np.ndarray | None,
                     lower: np.ndarray, upper: np.ndarray) -> None:
        if self.scene_kind == "backend":
            ax = self.fig.add_subplot(cell)
            ax.set_axis_off()
            self.scene_image = ax.imshow(np.zeros((9, 16, 3), dtype=np.uint8), interpolation="bilinear")
            ax.set_title("MuJoCo scene: iiwa, probe, patient; image plane (cyan), goal plane (green)", fontsize=self._fs)
            self.ax_scene = ax
            return
        from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # (importing mplot3d registers "3d")

        ax = self.fig.add_subplot(cell, projection="3d", computed_zorder=False)
        self.ax_scene = ax
        step = max(1, int(round(max(len(xs), len(ys)) / 40)))
        X, Y = np.meshgrid(xs[::step], ys[::step], indexing="ij")
        Z = np.array(zs[::step, ::step], dtype=float)
        if footprint is not None:
            Z = np.where(footprint[::step, ::step], Z, np.nan)
        ax.plot_surface(X * 1e3, Y * 1e3, Z * 1e3, color=SKIN, alpha=0.55, linewidth=0, antialiased=False,
                        shade=True, zorder=1, rcount=X.shape[0], ccount=X.shape[1])
        goal_outline = plane_outline(self.goal, self.probe) * 1e3
        self.goal_plane = Poly3DCollection([goal_outline], facecolor=(*GOAL_PLANE, 0.35), edgecolor=GOAL_PLANE, linewidth=1.0, zorder=2)
        ax.add_collection3d(self.goal_plane)
        self.current_plane = Poly3DCollection([goal_outline], facecolor=(*CURRENT_PLANE, 0.45), edgecolor=CURRENT_PLANE, linewidth=1.2, zorder=3)
        ax.add_collection3d(self.current_plane)
        (self.path3d,) = ax.plot([], [], [], color=CURRENT_PLANE, linewidth=1.2, zorder=4)
        self._draw_probe_lines(self.goal, GOAL_PROBE, zorder=5, width=3.0)
        self.probe_lines = self._draw_probe_lines(self.goal, PROBE, zorder=6, width=5.0 * max(self._scale, 0.6))
        zmax = float(np.nanmax(zs)) + PROBE_BODY + 0.005
        ax.set_xlim(lower[0] * 1e3, upper[0] * 1e3)
        ax.set_ylim(lower[1] * 1e3, upper[1] * 1e3)
        ax.set_zlim(lower[2] * 1e3, zmax * 1e3)
        ax.set_box_aspect((upper[0] - lower[0], upper[1] - lower[1], zmax - lower[2]), zoom=1.1)
        ax.view_init(elev=28, azim=-58)
        for axis_label, setter in (("x (mm)", ax.set_xlabel), ("y (mm)", ax.set_ylabel), ("z (mm)", ax.set_zlabel)):
            setter(axis_label, fontsize=self._fs * 0.8, labelpad=-4)
        ax.tick_params(labelsize=self._fs * 0.7, pad=-2)
        ax.set_title("current plane (green), goal plane (blue), patient surface", fontsize=self._fs)

    def _draw_probe_lines(self, pose: ProbePose, colour: tuple[float, float, float], zorder: int, width: float) -> list[Any]:
        """The probe as a thick body above the face plus a bar along the array (y_P)."""
        ax = self.ax_scene
        body, bar = self._probe_segments(pose)
        (l1,) = ax.plot(*body.T, color=colour, linewidth=width, solid_capstyle="butt", zorder=zorder)
        (l2,) = ax.plot(*bar.T, color=colour, linewidth=width * 0.6, solid_capstyle="butt", zorder=zorder)
        return [l1, l2]

    @staticmethod
    def _probe_segments(pose: ProbePose) -> tuple[np.ndarray, np.ndarray]:
        p = pose.position
        body = np.stack([p, p - PROBE_BODY * pose.z_axis]) * 1e3
        half = 0.012
        bar = np.stack([p - half * pose.y_axis, p + half * pose.y_axis]) * 1e3
        return body, bar

    def _build_top_view(self, cell: Any, xs: np.ndarray, ys: np.ndarray, zs: np.ndarray, footprint: np.ndarray | None) -> None:
        ax = self.fig.add_subplot(cell)
        self.ax_top = ax
        # spine (y) horizontal, lateral (x) vertical: the long axis fills the wide panel;
        # z[i, j] at (xs[i], ys[j]) so rows run along x (vertical), columns along y
        height = np.array(zs, dtype=float) * 1e3
        if footprint is not None:
            height = np.where(np.asarray(footprint, dtype=bool), height, np.nan)
        extent = (ys[0] * 1e3, ys[-1] * 1e3, xs[0] * 1e3, xs[-1] * 1e3)
        ax.imshow(height, origin="lower", extent=extent, cmap="copper", alpha=0.45, aspect="equal", interpolation="nearest")
        g = self.goal.position * 1e3
        ax.plot([g[1]], [g[0]], marker="*", color="red", markersize=14 * max(self._scale, 0.6), linestyle="none", zorder=5, label="goal")
        (self.top_path,) = ax.plot([], [], color=CURRENT_PLANE, linewidth=1.6, zorder=3, label="trajectory")
        (self.top_start,) = ax.plot([], [], marker="o", color=CURRENT_PLANE, markersize=5, linestyle="none", zorder=4)
        (self.top_probe,) = ax.plot([], [], color=PROBE, linewidth=2.5, zorder=6, label="probe (array)")
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_xlabel("y (mm, along the spine)", fontsize=self._fs * 0.85)
        ax.set_ylabel("x (mm)", fontsize=self._fs * 0.85)
        ax.tick_params(labelsize=self._fs * 0.75)
        ax.set_title("top view: trajectory (green), goal (red star)", fontsize=self._fs)

    def _build_images(self, gs: Any, goal_image: np.ndarray) -> None:
        h, w = goal_image.shape
        ax = self.fig.add_subplot(gs[0, 1])
        self.ax_image = ax
        self.image = ax.imshow(np.zeros_like(goal_image), cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        ax.set_axis_off()
        self.image_title = ax.set_title("current image", fontsize=self._fs)
        kw = dict(transform=ax.transAxes, fontsize=self._fs * 1.05, fontweight="bold", va="top",
                  bbox=dict(facecolor="black", alpha=0.55, edgecolor="none", pad=1.5))
        self.text_pose = ax.text(0.02, 0.98, "", ha="left", **kw)
        self.text_conf = ax.text(0.98, 0.98, "", ha="right", **kw)

        axg = self.fig.add_subplot(gs[0, 2])
        axg.imshow(goal_image, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        axg.set_axis_off()
        axg.set_title("goal image (standard plane)", fontsize=self._fs)
        self.ax_goal = axg

        axc = self.fig.add_subplot(gs[1, 1])
        self.ax_conf = axc
        self.conf_image = axc.imshow(np.zeros((h, w)), cmap="viridis", vmin=0.0, vmax=1.0, interpolation="nearest")
        axc.set_axis_off()
        if self.roi is not None:
            rs, cs = self.roi
            axc.add_patch(Rectangle((cs.start - 0.5, rs.start - 0.5), cs.stop - cs.start, rs.stop - rs.start,
                                    fill=False, edgecolor="yellow", linewidth=1.8))
        self.conf_title = axc.set_title("confidence map", fontsize=self._fs)
        self.conf_text = axc.text(0.5, 0.04, "", transform=axc.transAxes, ha="center", va="bottom", color="yellow",
                                  fontsize=self._fs * 1.05, fontweight="bold",
                                  bbox=dict(facecolor="black", alpha=0.55, edgecolor="none", pad=1.5))

    def _build_readout(self, cell: Any) -> None:
        sub = cell.subgridspec(2, 1, height_ratios=[1.2, 1.0], hspace=0.08)
        ax = self.fig.add_subplot(sub[0])
        ax.set_axis_off()
        self.ax_text = ax
        self.readout = ax.text(0.0, 1.0, "", transform=ax.transAxes, ha="left", va="top", family="monospace",
                               fontsize=self._fs * 0.9, linespacing=1.4)
        # errors over the steps: position (mm, left axis) and orientation (deg, right axis)
        axe = self.fig.add_subplot(sub[1])
        self.ax_err = axe
        (self.err_d,) = axe.plot([], [], color="tab:blue", linewidth=1.4, label="position error (mm)")
        axe.set_ylabel("mm", fontsize=self._fs * 0.8, color="tab:blue")
        axe.set_xlabel("step", fontsize=self._fs * 0.8, labelpad=1)
        axe.tick_params(labelsize=self._fs * 0.7)
        axt = axe.twinx()
        self.ax_err_deg = axt
        (self.err_t,) = axt.plot([], [], color="tab:orange", linewidth=1.4, label="orientation error (deg)")
        axt.set_ylabel("deg", fontsize=self._fs * 0.8, color="tab:orange")
        axt.tick_params(labelsize=self._fs * 0.7)
        axe.axhline(10.0, color="tab:blue", linewidth=0.6, linestyle=":")
        axe.text(0.98, 0.95, "pose error: mm (blue), deg (orange)", transform=axe.transAxes, ha="right", va="top",
                 fontsize=self._fs * 0.75)
        self._errors: list[tuple[int, float, float]] = []

    # -- per step ---------------------------------------------------------------------
    def update(self, view: StepView) -> None:
        """Show ``view``."""
        traj = np.asarray(view.trajectory, dtype=float).reshape(-1, 3) * 1e3
        if self.scene_kind == "backend":
            if view.scene is not None:
                self.scene_image.set_data(view.scene)
                self.scene_image.set_extent((-0.5, view.scene.shape[1] - 0.5, view.scene.shape[0] - 0.5, -0.5))
        else:
            self.current_plane.set_verts([plane_outline(view.achieved, self.probe) * 1e3])
            self.path3d.set_data_3d(traj[:, 0], traj[:, 1], traj[:, 2])
            body, bar = self._probe_segments(view.achieved)
            self.probe_lines[0].set_data_3d(*body.T)
            self.probe_lines[1].set_data_3d(*bar.T)
        self.top_path.set_data(traj[:, 1], traj[:, 0])
        self.top_start.set_data(traj[:1, 1], traj[:1, 0])
        p, y_axis = view.achieved.position * 1e3, view.achieved.y_axis
        half = 12.0 * y_axis
        self.top_probe.set_data([p[1] - half[1], p[1] + half[1]], [p[0] - half[0], p[0] + half[0]])

        self.image.set_data(view.image)
        action = "reset" if view.action is None else f"action {ACTION_NAMES[view.action]}"
        self.image_title.set_text(f"current image, step {view.step} ({action})")
        if view.pose_improvement is None:
            self.text_pose.set_text("Δd+Δθ  --")
            self.text_pose.set_color("white")
        else:
            self.text_pose.set_text(f"Δd+Δθ {view.pose_improvement:+.2f}")
            self.text_pose.set_color(_bright(signed_colour(round(view.pose_improvement, 2))))
        if view.confidence_change is None:
            self.text_conf.set_text("Δc  --")
            self.text_conf.set_color("white")
        else:
            self.text_conf.set_text(f"Δc {view.confidence_change:+.3f}")
            self.text_conf.set_color(_bright(signed_colour(round(view.confidence_change, 3))))
        if view.confidence_map is not None:
            self.conf_image.set_data(view.confidence_map)
            self.conf_text.set_text(f"ROI mean c = {view.confidence:.3f}" if view.confidence is not None else "")
        else:
            self.conf_image.set_data(np.zeros_like(view.image, dtype=float))
            self.conf_text.set_text("confidence map unavailable")
        self.readout.set_text(self._readout_text(view))
        if view.step == 0:
            self._errors = []
        self._errors.append((view.step, view.position_error_mm, view.orientation_error_deg))
        steps, d, t = (np.array(v, dtype=float) for v in zip(*self._errors))
        self.err_d.set_data(steps, d)
        self.err_t.set_data(steps, t)
        xmax = max(10.0, float(steps[-1]) + 1.0)
        self.ax_err.set_xlim(0.0, xmax)
        self.ax_err.set_ylim(0.0, max(12.0, float(np.nanmax(d)) * 1.08))
        self.ax_err_deg.set_ylim(0.0, max(12.0, float(np.nanmax(t)) * 1.08))

    @staticmethod
    def _readout_text(view: StepView) -> str:
        task = TaskConfig()
        success = task.succeeded(view.position_error_mm, view.orientation_error_deg)
        lines = [
            f"step {view.step:<4d} {view.event}",
            f"error     {view.position_error_mm:6.2f} mm  {view.orientation_error_deg:6.2f} deg",
            f"step size {view.step_size_mm:3.0f} mm / {view.step_size_deg:.0f} deg",
            f"tilt      {view.tilt_deg:6.2f} deg",
            f"{task.success_rule()}: {'yes' if success else 'no'}",
        ]
        extra = [f"{key} {value}" for key, value in (view.extra or {}).items()]
        if extra:
            lines.append("  ".join(extra))
        return "\n".join(lines)

    def render(self) -> np.ndarray:
        """The current frame as ``(height, width, 3)`` uint8."""
        self.canvas.draw()
        rgba = np.asarray(self.canvas.buffer_rgba())
        return np.ascontiguousarray(rgba[..., :3])

    def panel_box(self, name: str) -> tuple[int, int, int, int]:
        """Pixel box ``(row0, row1, col0, col1)`` of a panel in the frame: ``"scene"``,
        ``"top"``, ``"image"``, ``"goal"``, ``"confidence"``."""
        ax = {"scene": self.ax_scene, "top": self.ax_top, "image": self.ax_image, "goal": self.ax_goal,
              "confidence": self.ax_conf}[name]
        bbox = ax.get_position()
        w, h = self.size
        r0, r1 = int(round((1 - bbox.y1) * h)), int(round((1 - bbox.y0) * h))
        c0, c1 = int(round(bbox.x0 * w)), int(round(bbox.x1 * w))
        return max(r0, 0), min(r1, h), max(c0, 0), min(c1, w)

    def close(self) -> None:
        self.fig.clear()


def _bright(colour: tuple[float, float, float]) -> tuple[float, float, float]:
    """A lighter variant of a signed colour for text on the dark image."""
    if colour == POSITIVE:
        return (0.25, 1.0, 0.25)
    if colour == NEGATIVE:
        return (1.0, 0.3, 0.3)
    return (0.85, 0.85, 0.85)


def contact_sheet(frames: Sequence[np.ndarray], columns: int = 3, margin: int = 6) -> np.ndarray:
    """Tile equally sized RGB frames row-major on a white background."""
    if not frames:
        raise ValueError("a contact sheet needs at least one frame")
    h, w = frames[0].shape[:2]
    rows = int(np.ceil(len(frames) / columns))
    cols = min(columns, len(frames))
    sheet = np.full((rows * h + (rows + 1) * margin, cols * w + (cols + 1) * margin, 3), 255, dtype=np.uint8)
    for i, frame in enumerate(frames):
        r, c = divmod(i, columns)
        y0, x0 = margin + r * (h + margin), margin + c * (w + margin)
        sheet[y0 : y0 + h, x0 : x0 + w] = frame[:, :, :3]
    return sheet


def select_frames(count: int, available: int) -> list[int]:
    """``count`` indices spread evenly over ``available`` frames, first and last included."""
    if available <= 0:
        return []
    count = max(1, min(count, available))
    return sorted(set(int(round(i)) for i in np.linspace(0, available - 1, count)))
