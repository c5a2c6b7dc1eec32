"""Episode videos: frames with the force trace beside them, MP4 and PNG strips.

The force plot is drawn once with matplotlib (axes, labels, the whole trace); each video frame
gets a copy with a cursor at its time and the future part of the trace faded, so a 200-frame
episode costs one plot, not 200.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mjbem._optional import require

__all__ = ["ForcePanel", "write_video", "write_strip", "gl_available"]


def gl_available() -> tuple[bool, str]:
    """Whether MuJoCo can render offscreen here, and why not.

    Returns
    -------
    ok : bool
    reason : str
        The backend (``MUJOCO_GL``) or the error met creating a context.
    """
    import os

    import mujoco

    try:
        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
        with mujoco.Renderer(model, 8, 8) as r:
            r.update_scene(mujoco.MjData(model))
            r.render()
    except Exception as exc:  # noqa: BLE001 - any GL failure means "no video"
        return False, f"{type(exc).__name__}: {exc}"
    return True, os.environ.get("MUJOCO_GL", "default")


class ForcePanel:
    """A force-against-time plot to put beside video frames.

    Parameters
    ----------
    times : (k,) float
        s.
    forces : (k,) float, or dict of str -> (k,) float
        Force magnitude (N) at each time; a dict draws one labelled curve per instrument.
    height : int
        Panel height (pixels), usually the video's.
    width : int, optional
        Panel width (pixels); default ``height``.
    target : float or (k,) float, optional
        Target force (N), drawn dashed.
    limit : float, optional
        A force limit (N), drawn in red.
    title : str
    colour_bar : float, optional
        With the organ coloured by its displacement
        (:meth:`mjbem.plugin.scene.ScenePlugin.colour_by_displacement`): the scale (m) at the
        map's top; the panel then carries the matching colour bar (mm).
    """

    def __init__(self, times, forces, height: int, width: int | None = None, *, target=None,
                 limit=None, title: str = "force on the instrument", colour_bar=None):
        require("matplotlib", "render")
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        self.times = np.asarray(times, dtype=float)
        curves = ({str(k): np.asarray(v, dtype=float) for k, v in forces.items()}
                  if isinstance(forces, dict) else {"|F| (N)": np.asarray(forces, dtype=float)})
        if not curves:
            raise ValueError("forces must hold at least one curve")
        for label, f in curves.items():
            if self.times.shape != f.shape or self.times.ndim != 1 or len(self.times) == 0:
                raise ValueError(f"times and forces[{label!r}] must be equal, non-empty 1-D arrays, "
                                 f"got {self.times.shape} and {f.shape}")
        forces = np.concatenate(list(curves.values()))
        width = height if width is None else width
        dpi = 100
        fig, ax = plt.subplots(figsize=(width / dpi, height / dpi), dpi=dpi)
        colours = ("tab:blue", "tab:orange", "tab:green", "tab:purple")
        for i, (label, f) in enumerate(curves.items()):
            ax.plot(self.times, f, color=colours[i % len(colours)], lw=1.5, label=label)
        if target is not None:
            ax.plot(self.times, np.broadcast_to(target, self.times.shape), "k--", lw=1, label="target")
        if limit is not None:
            ax.axhline(limit, color="tab:red", lw=1, label="limit")
        top = max(float(np.nanmax(forces)) if forces.size else 1.0, float(np.max(target)) if target is not None else 0.0)
        ax.set_ylim(0, 1.15 * max(top, 1e-3) if limit is None else 1.1 * max(top, limit))
        ax.set_xlim(self.times[0], self.times[-1] if self.times[-1] > self.times[0] else self.times[0] + 1)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("force (N)")
        ax.set_title(title, fontsize=9)
        ax.legend(loc="upper left", fontsize=7)
        ax.grid(alpha=0.3)
        if colour_bar is not None:
            _add_colour_bar(fig, ax, float(colour_bar))
        fig.tight_layout()
        fig.canvas.draw()
        self.image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        h = self.image.shape[0]
        # pixel columns of each time, and the plot area's rows
        xy = ax.transData.transform(np.c_[self.times, np.zeros_like(self.times)])
        self._cols = np.clip(np.round(xy[:, 0]).astype(int), 0, self.image.shape[1] - 1)
        bbox = ax.get_window_extent()
        self._rows = (max(0, int(h - bbox.y1)), min(h, int(h - bbox.y0)))
        self._right = int(bbox.x1)
        plt.close(fig)

    def frame(self, k: int) -> np.ndarray:
        """The panel at sample ``k``: a cursor there, what comes later faded."""
        img = self.image.copy()
        c = int(self._cols[min(max(k, 0), len(self._cols) - 1)])
        r0, r1 = self._rows
        future = img[r0:r1, c + 1 : self._right]
        img[r0:r1, c + 1 : self._right] = (255 - (255 - future.astype(np.int16)) // 4).astype(np.uint8)
        img[r0:r1, max(c - 1, 0) : c + 1] = (40, 40, 40)
        return img


def _add_colour_bar(fig, ax, scale: float) -> None:
    """The displacement colour bar (mjbem.plugin.render's map, 0 to ``scale`` m, in mm) at the
    plot's right."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import ListedColormap, Normalize

    from mjbem.plugin.render import colour_table

    mappable = ScalarMappable(Normalize(0.0, scale * 1e3), ListedColormap(colour_table() / 255.0))
    bar = fig.colorbar(mappable, ax=ax, fraction=0.05, pad=0.02)
    bar.set_label("organ displacement (mm)", fontsize=7)
    bar.ax.tick_params(labelsize=6)


def side_by_side(frame: np.ndarray, panel: np.ndarray) -> np.ndarray:
    """``frame`` and ``panel`` next to each other (the panel padded or cut to the frame's height)."""
    h = frame.shape[0]
    p = panel[:h]
    if p.shape[0] < h:
        p = np.vstack([p, np.full((h - p.shape[0],) + p.shape[1:], 255, np.uint8)])
    return np.hstack([frame, p])


def write_video(path, frames, fps: float) -> Path:
    """Write RGB frames to an MP4 (H.264 via imageio-ffmpeg)."""
    imageio = require("imageio", "render")
    require("imageio_ffmpeg", "render")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(str(path), fps=fps, codec="libx264", quality=7,
                            macro_block_size=8, ffmpeg_log_level="error") as w:
        for f in frames:
            w.append_data(np.asarray(f))
    return path


def write_strip(path, frames, count: int = 6) -> Path:
    """A PNG of ``count`` frames evenly spaced over the episode, side by side."""
    imageio = require("imageio", "render")
    frames = list(frames)
    if not frames:
        raise ValueError("no frames to write")
    idx = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(str(path), np.hstack([frames[i] for i in idx]))
    return path
