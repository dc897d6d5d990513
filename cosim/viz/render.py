"""``cosim render``: an animation of a recorded run (MP4 or GIF), from its run folder alone.

Each frame shows every vehicle's footprint and heading, each AV's shared plan (the ``plan`` of its
latest recorded command in ``bus.log``) as a line ahead of it, the road segment it is in, the time and
each AV's speed. The video plays in sim time: at ``fps`` frames per second, frame ``i`` shows the step
recorded at ``i / fps`` seconds after the first. The static picture (network, parked cars) is drawn
once; each frame restores it and redraws only the moving artists, which are updated in place.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cosim.core import bus
from cosim.core.errors import BadMessage, UserError
from cosim.recorder import read_bus_log
from cosim.viz import plot
from cosim.viz.folder import RunFolder, check_output, load

FORMATS = (".mp4", ".gif")
"""Output suffixes: MP4 (H.264 via imageio-ffmpeg) or GIF (pillow)."""
WIDTH_PX = 960
"""Frame width [px]; the height follows the view's aspect (even, as H.264 needs)."""
FOLLOW_VIEW = 40.0
"""Width of the view that follows an AV [m]."""


@dataclass(frozen=True)
class Rendered:
    """What :func:`render` wrote."""

    path: Path
    """The video file."""
    frames: int
    """Number of frames."""
    fps: float
    """Frames per second."""
    seconds: float
    """Wall time of the rendering [s]."""


def plans(run_dir: Path) -> dict[str, list[tuple[int, tuple, float]]]:
    """Per AV, ``(step, plan, plan_dt)`` of every accepted command in ``bus.log`` that carries a plan."""
    out: dict[str, list[tuple[int, tuple, float]]] = {}
    path = run_dir / "bus.log"
    if not path.is_file():
        return out
    try:
        for kind, step, _t, av, _note, payload in read_bus_log(path):
            if kind != "cmd":
                continue
            try:
                cmd = bus.decode(payload, bus.Command)
            except BadMessage:
                continue
            out.setdefault(av, []).append((int(step), tuple(cmd.plan), float(cmd.plan_dt)))
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: cannot read the recorded bus messages ({e})") from None
    return out


def _segment_index(run: RunFolder) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per AV, the steps of its segment completions and the segment it is in from each on."""
    out = {}
    for e in run.events:
        if e.get("event") == "segment_completed":
            out.setdefault(e["av"], []).append((int(e["step"]), int(e["segment"]) + 1))
    return {k: (np.array([s for s, _ in v]), np.array([i for _, i in v])) for k, v in out.items()}


def frame_steps(steps: np.ndarray, dt: float, fps: float) -> np.ndarray:
    """The recorded step index (into ``steps``) each frame shows: ``round(len(steps) · dt · fps)`` frames."""
    n = max(1, round(len(steps) * dt * fps))
    return np.minimum(len(steps) - 1, np.floor(np.arange(n) / (fps * dt) + 1e-9).astype(int))


def render(
    run_dir: Path | str,
    out: Path | str,
    fps: float = 10.0,
    follow: str | None = None,
    force: bool = False,
    progress: bool = True,
) -> Rendered:
    """Write the animation of a run folder to ``out`` (``.mp4`` or ``.gif``).

    ``follow``: an AV id the view follows (default: the whole network, or the first AV on a long road).

    Raises:
        UserError: a bad run folder, output path, ``fps`` or AV id.
    """
    t0 = time.perf_counter()
    if not (fps > 0 and math.isfinite(fps)):
        raise UserError(f"--fps {fps}: expected a positive number of frames per second")
    run = load(run_dir)
    out = check_output(Path(out), FORMATS, force)
    if follow is not None and follow not in run.av_ids:
        raise UserError(f"--follow {follow!r}: not an AV of this run; expected one of {', '.join(run.av_ids)}")
    if len(run) == 0:
        raise UserError(f"{run.path / 'trajectories.csv'}: no recorded steps to render")
    boundary, spots, segments, background = plot.run_geometry(run)
    if follow is None and plot._panels(boundary.bounds)[0] > 1 and run.av_ids:
        follow = run.av_ids[0]
    writer_fps = fps
    frames = _Frames(run, boundary, spots, segments, follow, plans(run.path), background)
    steps = frames.steps
    which = frame_steps(steps, run.dt, fps)
    import imageio.v2 as imageio
    from tqdm import tqdm

    if out.suffix.lower() == ".gif":
        writer = _GifWriter(out, writer_fps)
    else:
        writer = imageio.get_writer(
            out, format="FFMPEG", fps=writer_fps, codec="libx264", pixelformat="yuv420p", macro_block_size=2,
            ffmpeg_log_level="error", output_params=["-preset", "veryfast"],
        )  # fmt: skip  (x264's veryfast: half the encoding time of its default, files as small)
    try:
        last, image = -1, None
        for j in tqdm(which, desc=f"render {out.name}", unit="frame", disable=not progress, leave=False):
            if j != last:
                image = frames.draw(int(j))
                last = j
            writer.append_data(image)
    except BaseException:
        writer.close()
        out.unlink(missing_ok=True)  # no half-written video left behind
        raise
    writer.close()
    frames.close()
    return Rendered(out, len(which), fps, time.perf_counter() - t0)


def _clamp(centre: float, lo: float, hi: float, size: float) -> float:
    """A view's centre on one axis: on ``centre``, but within ``[lo, hi]`` (in its middle if it is narrower)."""
    if hi - lo <= size:
        return 0.5 * (lo + hi)
    return min(max(centre, lo + 0.5 * size), hi - 0.5 * size)


class _GifWriter:
    """GIF frames through pillow, all mapped onto one palette (from the first frame and the vehicle colours).

    Pillow's own palette per frame costs ~15x the drawing. The frames are kept until ``close``: about
    1 MB each; MP4 streams instead.
    """

    def __init__(self, path: Path, fps: float) -> None:
        self.path, self.fps, self.frames, self.palette = path, fps, [], None

    def append_data(self, rgb: np.ndarray) -> None:
        """Add one RGB frame."""
        from PIL import Image

        im = Image.fromarray(rgb)
        if self.palette is None:
            from matplotlib.colors import to_rgb

            colors = [*plot.AV_COLORS, plot.HUMAN_COLOR, plot.PARKED_COLOR, "red", "black", "white", "0.93"]
            swatch = np.array([[to_rgb(c) for c in colors]]) * 255
            strip = np.repeat(np.repeat(swatch, 16, axis=0), 64, axis=1).astype(np.uint8)
            both = np.zeros((rgb.shape[0] + strip.shape[0], max(rgb.shape[1], strip.shape[1]), 3), np.uint8)
            both[: rgb.shape[0], : rgb.shape[1]], both[rgb.shape[0] :, : strip.shape[1]] = rgb, strip
            self.palette = Image.fromarray(both).quantize(colors=255, method=Image.Quantize.MEDIANCUT)
        self.frames.append(im.quantize(palette=self.palette, dither=Image.Dither.NONE))

    def close(self) -> None:
        """Write the file."""
        if self.frames:
            first, *rest = self.frames
            first.save(self.path, format="GIF", save_all=True, append_images=rest, duration=round(1000 / self.fps),
                       loop=0)  # fmt: skip
        self.frames = []


class _Frames:
    """The figure of the animation: static background drawn once, moving artists updated in place."""

    def __init__(
        self, run: RunFolder, boundary: Any, spots: list, segments: list, follow: str | None, av_plans: dict,
        background: list = (),
    ) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.collections import LineCollection, PolyCollection
        from matplotlib.patches import Polygon as MplPolygon

        self.run, self.follow, self.segments = run, follow, segments
        c = run.columns
        self.length, self.width = run.length_width()
        self.rev = run.reversing()
        step = c["step"]
        self.steps, self.first = np.unique(step, return_index=True)
        self.ends = np.append(self.first[1:], len(step))
        self.is_av = np.isin(c["id"], run.av_ids)
        self.av_index = {a: i for i, a in enumerate(run.av_ids)}
        self.plans = {
            av: (np.array([s for s, _, _ in v]), [(p, d) for _, p, d in v]) for av, v in av_plans.items() if v
        }
        self.seg_at = _segment_index(run)
        minx, miny, maxx, maxy = boundary.bounds
        pad = 2.0
        self.lo, self.hi = (minx - pad, miny - pad), (maxx + pad, maxy + pad)
        if follow is None:
            self.view = (minx - pad, maxx + pad, miny - pad, maxy + pad)
        else:
            w = min(FOLLOW_VIEW, maxx - minx + 2 * pad)
            self.view = (0.0, w, 0.0, min(w * 0.6, maxy - miny + 2 * pad) if maxy - miny < w else w * 0.6)
        vw, vh = self.view[1] - self.view[0], self.view[3] - self.view[2]
        dpi = 100
        h_px = max(240, 2 * round(WIDTH_PX * vh / vw / 2))
        self.fig = fig = plt.figure(figsize=(WIDTH_PX / dpi, h_px / dpi), dpi=dpi)
        self.ax = ax = fig.add_axes((0, 0, 1, 1))
        ax.set_axis_off()
        ax.set_aspect("equal", adjustable="datalim" if follow is None else "box")
        plot.draw_network(ax, boundary, spots, segments, labels=follow is None, background=background)
        ax.set_xlim(self.view[0], self.view[1])
        ax.set_ylim(self.view[2], self.view[3])
        # moving artists (animated: left out of the background, drawn each frame)
        self.others = PolyCollection([], fc=plot.HUMAN_COLOR, ec="k", lw=0.4, animated=True, zorder=3)
        self.avs = PolyCollection([], ec="k", lw=0.8, animated=True, zorder=4)
        self.heads = LineCollection([], colors="k", lw=1.0, animated=True, zorder=5)
        self.plan_lines = LineCollection([], lw=2.0, alpha=0.7, animated=True, zorder=5)
        self.seg_patches = {
            av: MplPolygon(np.zeros((3, 2)), closed=True, fc=plot.AV_COLORS[i % len(plot.AV_COLORS)], alpha=0.12,
                           ec="none", animated=True, visible=False, zorder=1)
            for i, av in enumerate(run.av_ids)
        }  # fmt: skip
        for a in (self.others, self.avs, self.heads, self.plan_lines, *self.seg_patches.values()):
            ax.add_artist(a) if not isinstance(a, MplPolygon) else ax.add_patch(a)
        # the text is drawn with pillow onto the finished frame: matplotlib's glyph rendering per frame
        # would cost more than all the rest of the frame
        from matplotlib import font_manager
        from PIL import ImageFont

        self.font = ImageFont.truetype(font_manager.findfont("DejaVu Sans Mono"), 14)
        self.animated = [*self.seg_patches.values(), self.others, self.avs, self.heads, self.plan_lines]
        self.av_colors = [plot.AV_COLORS[i % len(plot.AV_COLORS)] for i in range(len(run.av_ids))]
        self.canvas = fig.canvas
        self.background = None
        if follow is None:
            self.canvas.draw()
            self.background = self.canvas.copy_from_bbox(fig.bbox)

    def _plan(self, av: str, k: int) -> np.ndarray | None:
        """The plan of ``av``'s command at step ``k`` or the one before (a braking step has none)."""
        if av not in self.plans:
            return None
        steps, items = self.plans[av]
        i = int(np.searchsorted(steps, k, side="right")) - 1
        if i < 0 or steps[i] < k - 1 or not items[i][0]:
            return None
        return np.asarray(items[i][0], dtype=float)[:, :2]

    def draw(self, j: int) -> np.ndarray:
        """The RGB image of recorded step index ``j``."""
        c = self.run.columns
        rows = np.arange(self.first[j], self.ends[j])
        k = int(self.steps[j])
        x, y, h = c["x"][rows], c["y"][rows], c["h"][rows]
        ln, wd = self.length[rows], self.width[rows]
        verts = plot.footprint_verts(x, y, h, ln, wd)
        av_rows = self.is_av[rows]
        kinds = c["kind"][rows]
        others = ~av_rows
        self.others.set_verts(verts[others])
        self.others.set_facecolor(np.where(kinds[others] == "parked", plot.PARKED_COLOR, plot.HUMAN_COLOR))
        ids = c["id"][rows][av_rows]
        self.avs.set_verts(verts[av_rows])
        self.avs.set_facecolor([self.av_colors[self.av_index[a]] for a in ids])
        self.avs.set_linestyle(["--" if r else "-" for r in self.rev[rows][av_rows]])
        front = np.column_stack([x + 0.5 * ln * np.cos(h), y + 0.5 * ln * np.sin(h)])
        self.heads.set_segments(np.stack([np.column_stack([x, y]), front], axis=1))
        lines, colors, lines_txt = [], [], [f"t = {c['t'][rows[0]]:7.2f} s   step {k}"]
        centre = None
        for a, r in zip(ids, rows[av_rows], strict=True):
            i = self.av_index[a]
            p = self._plan(a, k)
            if p is not None and len(p):
                lines.append(np.vstack([[c["x"][r], c["y"][r]], p]))
                colors.append(self.av_colors[i])
            seg = None
            patch = self.seg_patches[a]
            if self.segments:
                st, idx = self.seg_at.get(a, (np.array([], int), np.array([], int)))
                n = int(np.searchsorted(st, k, side="right"))
                seg = int(idx[n - 1]) if n else 0
                if seg < len(self.segments):
                    patch.set_xy(np.asarray(self.segments[seg].polygon.exterior.coords))
                    patch.set_visible(True)
                else:
                    patch.set_visible(False)
            speed = c["speed"][r]
            info = f"{a:>5s} {speed:6.2f} m/s" + (" R" if self.rev[r] else "  ")
            if seg is not None:
                info += f"  segment {min(seg, len(self.segments) - 1) if seg < len(self.segments) else 'done'}"
            lines_txt.append(info)
            if a == self.follow:
                centre = (c["x"][r], c["y"][r])
        for a, patch in self.seg_patches.items():
            if a not in ids:
                patch.set_visible(False)
        self.plan_lines.set_segments(lines)
        self.plan_lines.set_color(colors)
        if self.background is None:
            if centre is not None:
                w, hh = self.view[1] - self.view[0], self.view[3] - self.view[2]
                cx = _clamp(centre[0], self.lo[0], self.hi[0], w)
                cy = _clamp(centre[1], self.lo[1], self.hi[1], hh)
                self.ax.set_xlim(cx - w / 2, cx + w / 2)
                self.ax.set_ylim(cy - hh / 2, cy + hh / 2)
            self.canvas.draw()
        else:
            self.canvas.restore_region(self.background)
        for a in self.animated:
            self.ax.draw_artist(a)
        return self._caption("\n".join(lines_txt))

    def _caption(self, text: str) -> np.ndarray:
        """The canvas as an RGB array with ``text`` in a white box at the top left, drawn by pillow."""
        from PIL import Image, ImageDraw

        w, h = self.canvas.get_width_height()
        im = Image.frombuffer("RGBA", (w, h), self.canvas.buffer_rgba(), "raw", "RGBA", 0, 1).convert("RGB")
        d = ImageDraw.Draw(im)
        box = d.multiline_textbbox((8, 6), text, font=self.font)
        d.rectangle((box[0] - 4, box[1] - 3, box[2] + 4, box[3] + 3), fill=(255, 255, 255))
        d.multiline_text((8, 6), text, font=self.font, fill=(0, 0, 0))
        return np.asarray(im)

    def close(self) -> None:
        """Release the figure."""
        import matplotlib.pyplot as plt

        plt.close(self.fig)
