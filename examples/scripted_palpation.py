"""Palpate the liver along a path with a scripted probe; save the force trace (CSV) and a plot.

The probe visits ``--points`` points evenly spaced along a straight line over the liver's upper
surface. At each it comes down, holds the target force for ``--hold`` seconds with the scripted
force controller (:class:`mjbem.envs.policies.ScriptedPalpation`), then lifts off and moves on.
Every 20 ms env step is one CSV row: time, tip position, force vector and magnitude, the point
being palpated and its target force. The plot shows |F| against time and the force held at each
point (a stiffness map along the path: F / indentation).

Usage::

    python examples/scripted_palpation.py                 # 5 points, out/scripted_palpation/
    python examples/scripted_palpation.py --quick         # 2 points, short holds
    python examples/scripted_palpation.py --steps 100     # stop after 100 env steps
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering without a display

import mjbem.envs  # noqa: E402
from mjbem.envs.policies import ScriptedPalpation  # noqa: E402

#: Height (m) the probe lifts to between points, above the next contact point.
LIFT = 0.006


class PalpationScan:
    """A scripted palpation scan over the liver (:class:`mjbem.envs.palpation.PalpationEnv`).

    Parameters
    ----------
    points : int
        Number of points along the path.
    force : float
        Target force (N) at every point.
    hold : float
        Time (s) each point is held after the force is reached.
    length : float
        Path length (m).
    seed : int
        Reset seed (material and start).
    render : bool
        Make :meth:`render` available (``rgb_array``).
    """

    def __init__(self, points: int = 5, force: float = 1.0, hold: float = 0.4,
                 length: float = 0.06, seed: int = 0, render: bool = False):
        if points < 1:
            raise ValueError(f"points must be >= 1, got {points}")
        self.env = mjbem.envs.make("mjbem/Palpation-v0", render_mode="rgb_array" if render else None,
                                   max_episode_steps=100_000).unwrapped
        self.env.reset(seed=seed)
        self.force = float(force)
        self.hold_steps = max(1, int(round(hold / self.env.control_dt)))
        pts = self.env.target_points
        centre = pts[np.argmin(np.linalg.norm(pts - pts.mean(axis=0), axis=1))]
        ends = centre + np.outer(np.linspace(-0.5, 0.5, points), [length, 0.0, 0.0])
        self.path = [self.env.set_target(p, force) for p in ends]
        self.controller = ScriptedPalpation()
        self.index, self.phase, self.held = 0, "press", 0
        self.env.set_target(self.path[0], force)
        self.rows: list = []
        self.done = False
        self.peaks: list = []

    def step(self) -> None:
        """One env step of the scan."""
        if self.done:
            return
        env = self.env
        tip = env.instruments[0].position(env.data)
        if self.phase == "press":
            action = self.controller(env)
            F = float(np.linalg.norm(env.force()))
            if abs(F - self.force) <= 0.05 * self.force:
                self.held += 1
            if self.held >= self.hold_steps:
                self.peaks.append((self.index, F, float(env._task["contact"][2] - tip[2])))
                self.phase, self.held = "lift", 0
        else:  # lift above the next point, then press there
            nxt = min(self.index + 1, len(self.path) - 1)
            goal = env._task["contact"] + [0.0, 0.0, LIFT]
            if self.index + 1 < len(self.path) and np.linalg.norm(env.force()) == 0 and tip[2] >= goal[2] - 1e-4:
                self.index = nxt
                env.set_target(self.path[nxt], self.force)
                self.phase = "press"
                goal = tip
            elif self.index + 1 >= len(self.path) and np.linalg.norm(env.force()) == 0:
                self.done = True
            d = goal - tip
            action = np.clip(d / (env.instruments[0].max_speed * env.control_dt), -1, 1) * 0.5
        _, _, term, _, info = env.step(np.asarray(action, np.float32))
        f = env.force()
        pos = env.instruments[0].position(env.data)
        self.rows.append([len(self.rows) * env.control_dt + env.control_dt, *pos, *f,
                          float(np.linalg.norm(f)), self.index, self.force])
        self.done = self.done or term

    def render(self) -> np.ndarray:
        return self.env.render()

    def save(self, out: Path) -> list[Path]:
        """Write ``force_trace.csv`` and ``force_trace.png`` into ``out``."""
        out.mkdir(parents=True, exist_ok=True)
        csv_path = out / "force_trace.csv"
        with csv_path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["time_s", "tip_x_m", "tip_y_m", "tip_z_m", "force_x_N", "force_y_N",
                        "force_z_N", "force_N", "point", "target_force_N"])
            w.writerows(self.rows)
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        data = np.asarray(self.rows)
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), gridspec_kw={"width_ratios": [2.2, 1]})
        axes[0].plot(data[:, 0], data[:, 7], lw=1.2)
        axes[0].axhline(self.force, color="k", ls="--", lw=0.8, label="target")
        axes[0].set(xlabel="time (s)", ylabel="|F| (N)", title="probe force along the path")
        axes[0].legend(fontsize=8)
        if self.peaks:
            idx, F, depth = np.asarray(self.peaks).T
            axes[1].bar(idx.astype(int), F / np.maximum(depth, 1e-6), color="tab:orange")
            axes[1].set(xlabel="point", ylabel="F / indentation (N/m)", title="local stiffness")
        fig.tight_layout()
        png = out / "force_trace.png"
        fig.savefig(png, dpi=110)
        plt.close(fig)
        return [csv_path, png]


def main(argv=None) -> list[Path]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=5)
    parser.add_argument("--force", type=float, default=1.0, help="target force (N)")
    parser.add_argument("--hold", type=float, default=0.4, help="hold time per point (s)")
    parser.add_argument("--steps", type=int, default=2000, help="at most this many env steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="2 points, 0.1 s holds")
    parser.add_argument("--out", default="out/scripted_palpation")
    args = parser.parse_args(argv)
    points, hold = (2, 0.1) if args.quick else (args.points, args.hold)
    scan = PalpationScan(points=points, force=args.force, hold=hold, seed=args.seed)
    for _ in range(args.steps):
        scan.step()
        if scan.done:
            break
    written = scan.save(Path(args.out))
    print(f"palpated {len(scan.peaks)} of {points} points in {len(scan.rows)} steps; "
          + ", ".join(f"point {int(i)}: {F:.3f} N at {d * 1e3:.2f} mm" for i, F, d in scan.peaks))
    print("wrote " + ", ".join(str(p) for p in written))
    return written


if __name__ == "__main__":
    main(sys.argv[1:])
