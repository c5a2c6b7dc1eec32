"""Render an episode offscreen: an MP4 with the force plotted beside the video, and a PNG strip.

Runs an environment's scripted policy (:mod:`mjbem.envs.policies`) with ``render_mode=
"rgb_array"`` (MuJoCo's offscreen renderer: ``MUJOCO_GL=egl``, or ``osmesa``), keeps a frame per
20 ms step, and writes ``episode.mp4`` (50 fps, imageio-ffmpeg) and ``strip.png`` (six frames).

Usage::

    python examples/render_episode.py                              # palpation, out/render_episode/
    python examples/render_episode.py --env mjbem/Retraction-v0 --camera overview
    python examples/render_episode.py --quick                      # 20 steps, 240 x 240
    python examples/render_episode.py --colour 3                   # organ coloured 0-3 mm
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is imported

import mjbem.envs  # noqa: E402
from mjbem.envs.policies import scripted_policy  # noqa: E402
from mjbem.envs.video import ForcePanel, side_by_side, write_strip, write_video  # noqa: E402


class EpisodeRenderer:
    """One scripted episode, a frame per step.

    Parameters
    ----------
    env_id : str
    seed : int
    width, height : int
        Frame size (pixels).
    camera : str, optional
        Camera name (default: the task's).
    colour : float, optional
        Colour the organ by its displacement, up to this (m) at the colour map's top, with a
        colour bar beside the force plot.
    """

    def __init__(self, env_id: str = "mjbem/Palpation-v0", seed: int = 0, width: int = 480,
                 height: int = 480, camera: str | None = None, colour: float | None = None):
        self.env_id = env_id
        self.env = mjbem.envs.make(env_id, render_mode="rgb_array", width=width, height=height,
                                   camera=camera)
        self.policy = scripted_policy(env_id)
        self.env.reset(seed=seed)
        self.colour = colour
        if colour is not None:
            u = self.env.unwrapped
            u.plugin.colour_by_displacement(u.organ_names[0], colour)
        self.frames = [self.render()]
        self.times, self.forces = [0.0], [0.0]
        self.done = False
        self.info: dict = {}

    def step(self) -> None:
        if self.done:
            return
        _, _, term, trunc, self.info = self.env.step(self.policy(self.env))
        self.times.append(self.times[-1] + self.env.unwrapped.control_dt)
        self.forces.append(float(self.info["force"]))
        self.frames.append(self.render())
        self.done = term or trunc

    def render(self) -> np.ndarray:
        return self.env.render()

    def save(self, out: Path) -> list[Path]:
        """``episode.mp4`` (frames with the force plot beside them) and ``strip.png``."""
        u = self.env.unwrapped
        h = self.frames[0].shape[0]
        panel = ForcePanel(self.times, self.forces, h, h, target=self.info.get("target_force"),
                           limit=getattr(u, "max_force", None) or getattr(u, "tear_force", None),
                           title=f"{self.env_id}: |F| on the instrument", colour_bar=self.colour)
        framed = [side_by_side(f, panel.frame(k)) for k, f in enumerate(self.frames)]
        video = write_video(out / "episode.mp4", framed, fps=self.env.metadata["render_fps"])
        strip = write_strip(out / "strip.png", framed[:: max(1, len(framed) // 12)] or framed, count=6)
        return [video, strip]


def main(argv=None) -> list[Path]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="mjbem/Palpation-v0", choices=sorted(mjbem.envs.ENVIRONMENTS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=None, help="at most N steps (default: episode)")
    parser.add_argument("--size", type=int, default=480, help="frame side (pixels)")
    parser.add_argument("--camera", default=None)
    parser.add_argument("--quick", action="store_true", help="20 steps, 240 x 240")
    parser.add_argument("--out", default="out/render_episode")
    parser.add_argument("--colour", type=float, default=None, metavar="MM",
                        help="colour the organ by its displacement, 0 to MM millimetres")
    args = parser.parse_args(argv)
    steps = 20 if args.quick else args.steps
    size = 240 if args.quick else args.size
    colour = None if args.colour is None else args.colour * 1e-3
    episode = EpisodeRenderer(args.env, args.seed, size, size, args.camera, colour)
    limit = steps or episode.env.spec.max_episode_steps
    for _ in range(limit):
        episode.step()
        if episode.done:
            break
    written = episode.save(Path(args.out))
    print(f"{args.env}: {len(episode.frames) - 1} steps, max |F| {max(episode.forces):.3f} N, "
          f"success {bool(episode.info.get('is_success'))}; wrote " + ", ".join(map(str, written)))
    return written


if __name__ == "__main__":
    main(sys.argv[1:])
