"""Animation of a run: the robot's footprint moving along the reference, with the torques.

Left: the reference path (dashed), the tracked point's trail, the reference point (x), and the
robot: a rectangular platform, two wheels on the axle at +-b from its midpoint and the tracked
point P_c at the offset d ahead of it.  Right: the wheel torques and the position error over the
whole run with a cursor at the current time.  Reads a :class:`Result`, never simulates;
matplotlib is imported lazily.  GIFs are written with Pillow (comes with matplotlib), MP4 needs
ffmpeg on the PATH.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..engine.result import Result
from . import style
from .io import atomic_write_bytes

__all__ = [
    "Geometry",
    "geometry_of",
    "animate",
    "still",
    "engine_view",
    "frame_times",
    "check_output",
    "PLATFORM_COLOR",
]

#: fill colour of the platform (a test finds the robot in the frames by it)
PLATFORM_COLOR = "#e4572e"
WHEEL_COLOR = "#222222"
FORMATS = (".gif", ".mp4")
#: points drawn per signal of the side panels (:func:`smctrack.output.plots.envelope`)
ENVELOPE_POINTS = 1200
#: largest |x|, |y| [m] a frame can draw (matplotlib's axis limits overflow near 1e308)
MAX_DRAWN = 1e100


@dataclass(frozen=True)
class Geometry:
    """What the drawing needs of the robot [m]: half axle width b, wheel radius r, offset d."""

    b: float
    r: float
    d: float


def geometry_of(result: Result, robot=None) -> Geometry:
    """From ``robot`` (RobotParams), else the result's ``meta["robot"]``, else the defaults
    (d from ``meta["true_d"]`` when present)."""
    from ..model.robot import RobotParams

    if robot is None:
        meta = result.meta.get("robot")
        robot = RobotParams(**meta) if isinstance(meta, dict) else None
    if robot is not None:
        return Geometry(b=robot.b, r=robot.r, d=robot.d)
    dflt = RobotParams()
    return Geometry(b=dflt.b, r=dflt.r, d=float(result.meta.get("true_d", dflt.d)))


def frame_times(result: Result, frames: int) -> np.ndarray:
    """``frames`` sample indices spread evenly over the run (first and last included)."""
    if frames < 1:
        raise ValueError(f"frames: must be >= 1, got {frames}")
    return np.unique(np.round(np.linspace(0, result.n - 1, frames)).astype(int))


def _thin(n: int, most: int = 2000) -> np.ndarray:
    """Indices of at most ``most`` samples of a smooth signal of length n (last one included)."""
    if n <= most:
        return np.arange(n)
    return np.unique(np.r_[np.linspace(0, n - 1, most).astype(int), n - 1])


def _footprint(x, y, phi, g: Geometry):
    """Polygons (platform, right wheel, left wheel) and the axle midpoint, for the tracked point
    at (x, y) with heading phi."""
    c, s = math.cos(phi), math.sin(phi)
    mx, my = x - g.d * c, y - g.d * s  # axle midpoint

    def rect(cx, cy, front, back, half):
        pts = [(front, half), (-back, half), (-back, -half), (front, -half)]
        return [(cx + c * a - s * b_, cy + s * a + c * b_) for a, b_ in pts]

    tw = 0.45 * g.r  # wheel half thickness
    platform = rect(mx, my, max(g.d, 0.5 * g.b) + 0.1 * g.b, 0.6 * g.b, g.b - 1.1 * tw)
    right = rect(mx + g.b * s, my - g.b * c, g.r, g.r, tw)
    left = rect(mx - g.b * s, my + g.b * c, g.r, g.r, tw)
    return platform, right, left, (mx, my)


class _Scene:
    """The figure and its artists; :meth:`draw` moves everything to sample k."""

    def __init__(self, r: Result, g: Geometry, dpi: float):
        from .plots import _plt, envelope, title_of

        plt = _plt()
        from matplotlib.patches import Polygon

        self.r, self.g = r, g
        self._trail_idx = _thin(r.n)
        self.fig = fig = plt.figure(figsize=(10, 4.6), dpi=dpi)
        gs = fig.add_gridspec(2, 2, width_ratios=[1.6, 1])
        ax = fig.add_subplot(gs[:, 0])
        at, ae = fig.add_subplot(gs[0, 1]), fig.add_subplot(gs[1, 1])
        ref = r.ref
        sel = _thin(r.n)
        ax.plot(ref[sel, 0], ref[sel, 1], "k--", lw=1.2, label="reference")
        color = style.palette([r.label])[r.label]
        (self.trail,) = ax.plot([], [], color=color, lw=1.4, label="tracked point (trail)")
        (self.refpt,) = ax.plot([], [], "kx", ms=8, mew=2, label="reference point", zorder=6)
        self.platform = Polygon(
            np.zeros((4, 2)), closed=True, fc=PLATFORM_COLOR, ec="k", lw=0.8, zorder=4
        )
        self.wheels = [
            Polygon(np.zeros((4, 2)), closed=True, fc=WHEEL_COLOR, ec="k", lw=0.5, zorder=5)
            for _ in range(2)
        ]
        for p in (self.platform, *self.wheels):
            ax.add_patch(p)
        (self.axle,) = ax.plot([], [], color="k", lw=1.0, zorder=5)
        (self.arm,) = ax.plot([], [], color="k", lw=1.0, zorder=5)
        (self.point,) = ax.plot([], [], "o", color=color, mec="k", ms=6, zorder=7)
        xy = np.vstack([ref[:, :2], r.pose[:, :2]])
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        reach = float(np.max(np.abs(np.r_[lo, hi])))
        if not reach <= MAX_DRAWN:
            raise ValueError(
                f"{r.label}: the path reaches |x| or |y| = {reach:.3g} m, too far to draw "
                f"(at most {MAX_DRAWN:g} m)"
            )
        pad = 1.3 * (g.b + g.r) + 0.05 * max(hi - lo)
        ax.set(
            xlim=(lo[0] - pad, hi[0] + pad),
            ylim=(lo[1] - pad, hi[1] + pad),
            aspect="equal",
            xlabel="x [m]",
            ylabel="y [m]",
        )
        ax.set_title(f"{title_of(r.label)}" + ("" if r.ok else f" (diverged at {r.t_stop:g} s)"))
        ax.legend(loc="upper left", fontsize=8, framealpha=0.85)
        self.time = ax.text(0.99, 0.02, "", transform=ax.transAxes, ha="right", va="bottom")
        held = slice(None, -1) if r.n > 1 else slice(None)
        color = style.palette([r.label])[r.label]
        for j, (name, col, ls) in enumerate(
            ((r"$\tau_r$", color, "-"), (r"$\tau_l$", "0.25", (0, (3, 1.5))))
        ):
            at.plot(
                *envelope(r.t[held], r.torque[held, j], ENVELOPE_POINTS),
                lw=0.6,
                color=col,
                ls=ls,
                alpha=0.8,
                zorder=3 - j,  # the right wheel's on top of the left's
                label=name,
            )
        at.set(ylabel="torque [N m]")
        at.set_title("wheel torques", loc="left")
        # the legend above the panel, right of its title: never on the curves
        at.legend(
            loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2, frameon=False, borderaxespad=0.1
        )
        ae.plot(*envelope(r.t, r.position_error, ENVELOPE_POINTS), color=color, lw=1.0)
        ae.set(xlabel="$t$ [s]", ylabel=r"$|(e_1, e_2)|$ [m]")
        ae.set_title("position error", loc="left")
        self.cursors = [a.axvline(r.t[0], color="#c00000", lw=1.2) for a in (at, ae)]
        # laid out once, labels and legends inside the frame, then frozen: every frame keeps
        # the same axes (and a frame need not lay the figure out again)
        fig.set_layout_engine("constrained", h_pad=0.06, w_pad=0.06, hspace=0.12, wspace=0.06)
        self.time.set_text(f"t = {r.t[-1]:.2f} s")  # (its widest text, for the layout)
        fig.canvas.draw()
        fig.set_layout_engine("none")
        self.time.set_text("")

    def artists(self):
        return [
            self.platform,
            *self.wheels,
            self.axle,
            self.arm,
            self.point,
            self.trail,
            self.refpt,
            self.time,
            *self.cursors,
        ]

    def frames(self, indices):
        """RGBA arrays (h, w, 4) of the frames at ``indices``.

        Blitting: the static parts are drawn once, then each frame restores that background and
        draws only the moving artists (a full redraw per frame is ~10x slower).
        """
        canvas = self.fig.canvas
        moving = self.artists()
        for a in moving:
            a.set_animated(True)
        canvas.draw()
        background = canvas.copy_from_bbox(self.fig.bbox)
        for k in indices:
            canvas.restore_region(background)
            self.draw(int(k))
            for a in moving:
                self.fig.draw_artist(a)
            yield np.asarray(canvas.buffer_rgba()).copy()

    def draw(self, k: int):
        r, g = self.r, self.g
        x, y, phi = r.pose[k]
        platform, right, left, (mx, my) = _footprint(x, y, phi, g)
        self.platform.set_xy(platform)
        self.wheels[0].set_xy(right)
        self.wheels[1].set_xy(left)
        c, s = math.cos(phi), math.sin(phi)
        self.axle.set_data([mx + g.b * s, mx - g.b * s], [my - g.b * c, my + g.b * c])
        self.arm.set_data([mx, x], [my, y])
        self.point.set_data([x], [y])
        sel = self._trail_idx[self._trail_idx <= k]
        self.trail.set_data(np.r_[r["x"][sel], x], np.r_[r["y"][sel], y])
        self.refpt.set_data([r.ref[k, 0]], [r.ref[k, 1]])
        self.time.set_text(f"t = {r.t[k]:.2f} s")
        for cur in self.cursors:
            cur.set_xdata([r.t[k], r.t[k]])

    def close(self):
        from .plots import _plt

        _plt().close(self.fig)


def check_output(out, still: bool = False) -> str:
    """The output's format ('.gif', '.mp4' or '.png'); ValueError when it cannot be written."""
    out = Path(out)
    suffix = out.suffix.lower()
    if still:
        if suffix != ".png":
            raise ValueError(f"out: a still frame is a .png file, got '{out.name}'")
        return suffix
    if suffix not in FORMATS:
        raise ValueError(f"out: expected a .gif or .mp4 file name, got '{out.name}'")
    if suffix == ".mp4" and shutil.which("ffmpeg") is None:
        raise ValueError(
            "out: writing .mp4 needs ffmpeg, which is not on the PATH; "
            "install ffmpeg or write a .gif"
        )
    return suffix


def animate(
    result: Result, out, frames: int = 100, fps: float = 20.0, dpi: float = 100.0, robot=None
) -> Path:
    """Write an animation of ``result`` to ``out`` (.gif, or .mp4 when ffmpeg is present)."""
    out = Path(out)
    suffix = check_output(out)
    if not 0 < fps <= 120:
        raise ValueError(f"fps: must be in (0, 120], got {fps}")
    if not 10 <= dpi <= 600:
        raise ValueError(f"dpi: must be in [10, 600], got {dpi}")
    idx = frame_times(result, frames)
    scene = _Scene(result, geometry_of(result, robot), dpi)
    try:
        if suffix == ".gif":
            data = _gif(scene.frames(idx), fps)
        else:
            data = _mp4(scene.frames(idx), fps, shutil.which("ffmpeg") or "ffmpeg")
    finally:
        scene.close()
    return atomic_write_bytes(out, data)


def _gif(frames, fps: float) -> bytes:
    """An endlessly looping GIF of RGBA frames, via Pillow (one adaptive palette per frame)."""
    import io

    from PIL import Image

    ims = [
        Image.fromarray(f[..., :3]).quantize(colors=255, method=Image.Quantize.MEDIANCUT)
        for f in frames
    ]
    buf = io.BytesIO()
    ims[0].save(
        buf,
        format="GIF",
        save_all=True,
        append_images=ims[1:],
        duration=max(10, round(1000 / fps)),
        loop=0,
        disposal=1,
    )
    return buf.getvalue()


def _mp4(frames, fps: float, ffmpeg: str) -> bytes:
    """An H.264 MP4 of RGBA frames, piped to ffmpeg."""
    import subprocess

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "animation.mp4"
        proc = None
        try:
            for f in frames:
                if proc is None:
                    h, w = f.shape[:2]
                    proc = subprocess.Popen(
                        [
                            ffmpeg,
                            "-y",
                            "-loglevel",
                            "error",
                            "-f",
                            "rawvideo",
                            "-pix_fmt",
                            "rgba",
                            "-s",
                            f"{w}x{h}",
                            "-r",
                            f"{fps:g}",
                            "-i",
                            "-",
                            "-vf",
                            "pad=ceil(iw/2)*2:ceil(ih/2)*2",
                            "-vcodec",
                            "libx264",
                            "-pix_fmt",
                            "yuv420p",
                            str(path),
                        ],
                        stdin=subprocess.PIPE,
                        stderr=subprocess.PIPE,
                    )
                assert proc.stdin is not None  # stdin=PIPE
                proc.stdin.write(f.tobytes())
            assert proc is not None  # frame_times gives at least one frame
            _, err = proc.communicate()
        finally:
            if proc is not None and proc.poll() is None:
                proc.kill()
        if proc.returncode != 0:
            raise RuntimeError(f"ffmpeg failed: {err.decode(errors='replace').strip()}")
        return path.read_bytes()


def still(result: Result, out, t: float, dpi: float = 110.0, robot=None) -> Path:
    """Write one frame, the sample nearest to time ``t``, as a PNG (for reports)."""
    import io

    out = Path(out)
    check_output(out, still=True)
    t0, t1 = float(result.t[0]), float(result.t[-1])
    if not (t0 <= t <= t1):
        raise ValueError(f"still: the time must be in [{t0:g}, {t1:g}] s, got {t:g}")
    k = int(np.argmin(np.abs(result.t - t)))
    scene = _Scene(result, geometry_of(result, robot), dpi)
    try:
        scene.draw(k)
        buf = io.BytesIO()
        scene.fig.savefig(buf, format="png", dpi=dpi)
    finally:
        scene.close()
    return atomic_write_bytes(out, buf.getvalue())


#: colours (RGBA) of the reference path and the trail drawn into the engine's view
REFERENCE_RGBA = (0.95, 0.55, 0.05, 1.0)  # orange: stands out on the grey floor
TRAIL_RGBA = (0.1, 0.35, 0.9, 1.0)
#: most segments of the reference path and of the trail in one frame
PATH_SEGMENTS = 300


def add_path(scene, xy: np.ndarray, rgba, width: float = 0.02, z: float = 0.025) -> int:
    """Append the polyline ``xy`` (n, 2) [m], a little above the floor, to an ``MjvScene`` as
    thin capsules (as many as the scene has room for); returns the number added."""
    from ..engine.simulate_mujoco import _mujoco

    mujoco = _mujoco()
    xy = np.asarray(xy, dtype=float)
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    if xy.shape[0] > PATH_SEGMENTS + 1:
        xy = xy[np.unique(np.linspace(0, xy.shape[0] - 1, PATH_SEGMENTS + 1).astype(int))]
    added = 0
    for a, b in zip(xy[:-1], xy[1:], strict=True):
        if scene.ngeom >= scene.maxgeom or np.allclose(a, b):
            continue
        g = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(
            g,
            mujoco.mjtGeom.mjGEOM_CAPSULE,
            np.zeros(3),
            np.zeros(3),
            np.zeros(9),
            np.asarray(rgba, dtype=np.float32),
        )
        mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, width, np.r_[a, z], np.r_[b, z])
        scene.ngeom += 1
        added += 1
    return added


def label_frame(image: np.ndarray, lines: list[str]) -> np.ndarray:
    """``image`` (h, w, 3) with ``lines`` of text on a white box in its top left corner."""
    from PIL import Image, ImageDraw, ImageFont

    im = Image.fromarray(image)
    draw = ImageDraw.Draw(im)
    size = max(11, image.shape[0] // 28)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the bitmap font
        font = ImageFont.load_default()
    text = "\n".join(lines)
    box = draw.multiline_textbbox((8, 6), text, font=font)
    draw.rectangle((box[0] - 4, box[1] - 3, box[2] + 4, box[3] + 3), fill=(255, 255, 255))
    draw.multiline_text((8, 6), text, fill=(0, 0, 0), font=font)
    return np.asarray(im)


def render_view(
    setup, frames: np.ndarray, width: int = 640, height: int = 480
) -> tuple[Result, list[np.ndarray]]:
    """Run ``setup`` on the MuJoCo plant and render the engine's own view (a camera following
    the chassis) at the sample indices ``frames``: (the result, RGB frames (height, width, 3)
    of the samples the run reached), each with the reference path (orange), the tracked point's
    trail so far (blue), and the controller, plant and time written in a corner.  Needs an
    OpenGL context: headless, ``MUJOCO_GL=egl`` (or ``osmesa``) set before mujoco is first
    imported; ``RuntimeError`` naming it otherwise (GLFW's own warnings are not shown)."""
    import warnings

    from ..engine.simulate_mujoco import _mujoco, build_model, simulate_mujoco
    from .plots import title_of

    mujoco = _mujoco()
    capture: dict[int, np.ndarray | None] = {int(k): None for k in frames}
    result = simulate_mujoco(setup, setup.reference_samples(), capture=capture)
    model = build_model(setup.true_robot, setup.plant)
    model.vis.global_.offwidth = max(width, int(model.vis.global_.offwidth))
    model.vis.global_.offheight = max(height, int(model.vis.global_.offheight))
    data = mujoco.MjData(model)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # glfw's GLFWError warnings: the error says it
            renderer = mujoco.Renderer(model, height, width)
    except Exception as exc:  # noqa: BLE001 - any GL failure: no context
        raise RuntimeError(
            "the engine's view needs an OpenGL context: set MUJOCO_GL=egl (or osmesa) "
            f"for a headless one ({' '.join(str(exc).split())[:160]})"
        ) from None
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = model.body("chassis").id
    cam.distance, cam.elevation, cam.azimuth = 6.0, -35.0, 120.0
    name = f"{title_of(result.label)} on the MuJoCo plant"
    images = []
    try:
        for k in sorted(capture):
            q = capture[k]
            if q is None:  # after the run stopped
                continue
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=cam)
            add_path(renderer.scene, result.ref[:, :2], REFERENCE_RGBA)
            add_path(renderer.scene, result.pose[: k + 1, :2], TRAIL_RGBA)
            image = renderer.render().copy()
            t = float(result.t[min(k, result.n - 1)])
            images.append(
                label_frame(
                    image, [name, f"t = {t:.2f} s", "orange: reference, blue: tracked point"]
                )
            )
    finally:
        renderer.close()
    return result, images


def engine_view(
    setup, out, frames: int, fps: float, dpi: float, still_t: float | None = None, log=None
) -> Path:
    """The run of ``setup`` on the MuJoCo plant rendered by the engine itself (a camera that
    follows the robot; headless EGL unless ``MUJOCO_GL`` says otherwise) into ``out``: a PNG
    still at ``still_t``, else ``frames`` frames as GIF or MP4 at ``fps``."""
    import io
    import os
    import shutil
    import sys

    from .io import atomic_write_bytes

    if "mujoco" not in sys.modules:  # headless rendering unless the user chose a backend
        os.environ.setdefault("MUJOCO_GL", "egl")

    out = Path(out)
    t = setup.grid()
    if still_t is not None:
        if not (t[0] <= still_t <= t[-1]):
            raise ValueError(f"still: the time must be in [{t[0]:g}, {t[-1]:g}] s, got {still_t:g}")
        idx = np.array([int(np.argmin(np.abs(t - still_t)))])
    else:
        idx = np.unique(np.round(np.linspace(0, t.size - 1, frames)).astype(int))
    scale = dpi / 100.0
    if log is not None:
        log(f"[dim]simulating and rendering {idx.size} frames[/dim]")
    try:
        _, images = render_view(setup, idx, width=int(640 * scale), height=int(480 * scale))
    except RuntimeError as exc:
        raise ValueError(f"plant: {exc}") from None
    if still_t is not None:
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(images[0]).save(buf, format="PNG")
        atomic_write_bytes(out, buf.getvalue())
    elif out.suffix.lower() == ".gif":
        atomic_write_bytes(out, _gif(images, fps))
    else:
        rgba = [np.dstack([im, np.full(im.shape[:2], 255, np.uint8)]) for im in images]
        atomic_write_bytes(out, _mp4(rgba, fps, shutil.which("ffmpeg") or "ffmpeg"))
    return out
