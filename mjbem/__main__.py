"""Command line of the main job: ``python -m mjbem`` (see ``--help``).

The main job itself is :mod:`mjbem.episode`; ``--env`` runs one scripted episode of an
environment instead (:mod:`mjbem.envs.rollout`). The GL backend is chosen here, before anything
imports MuJoCo (:mod:`mjbem.gl`).
"""

from __future__ import annotations

import argparse
import sys

from mjbem.gl import select_backend

DESCRIPTION = """\
mjbem's main job: a scripted press-and-grasp episode on the liver scene
(models/scenes/liver.xml). The probe presses the liver 3 mm and rises; the grasper
takes the liver's inferior border, lifts it 10 mm and lets go. Prints the force
trace summary and per-step timings, writes the force trace (CSV, every MuJoCo
step) and, where MuJoCo can render offscreen, a video with the force plot beside
it."""

EPILOG = """\
rendering: MuJoCo reads MUJOCO_GL when it is first imported. When it is unset and
there is no display, mjbem picks EGL (libegl1), else OSMesa (libosmesa6), and
prints which. Set MUJOCO_GL=egl, osmesa or glfw yourself to choose.

environments (--env): {envs}"""


def _env_ids() -> str:
    try:
        from mjbem.envs import ENVIRONMENTS
    except ImportError:
        return "install the gym extra to list them: pip install 'mjbem[gym]'"
    return ", ".join(sorted(ENVIRONMENTS))


class _Parser(argparse.ArgumentParser):
    """The epilog lists the env ids, found (importing the envs) only when help is shown."""

    def format_help(self) -> str:
        self.epilog = EPILOG.format(envs=_env_ids())
        return super().format_help()


def parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m mjbem", description=DESCRIPTION,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default=None, metavar="ID",
                   help="run one scripted episode of this Gymnasium environment instead")
    p.add_argument("--seed", type=int, default=0,
                   help="with --env: the reset seed (draws the target, the start and the "
                        "material); default 0")
    p.add_argument("--video", default="out/episode.mp4", metavar="PATH",
                   help="MP4 to write (default out/episode.mp4; '' for none)")
    p.add_argument("--trace", default="out/episode_forces.csv", metavar="PATH",
                   help="main job: force trace CSV (default out/episode_forces.csv)")
    p.add_argument("--colour", action="store_true",
                   help="main job: colour the liver in the video by its displacement (0-5 mm), "
                        "with a colour bar beside the force plot")
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    backend = select_backend()
    # a fresh install: the step kernels start compiling in the background before the imports
    # (the scene load waits for them; mjbem.compiling)
    from mjbem.compiling import precompile

    precompile()
    if args.env is not None:
        from mjbem.envs.rollout import run_episode

        print(f"rendering: {backend}")
        run_episode(args.env, seed=args.seed, video=args.video or None)
        return 0
    from mjbem.episode import run_press_and_grasp

    print(f"rendering: {backend}")
    run_press_and_grasp(video=args.video or None, trace=args.trace, colour=args.colour)
    return 0


if __name__ == "__main__":
    sys.exit(main())
