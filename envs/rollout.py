"""One environment episode with a scripted policy, its video, and what happened.

``run_episode()`` makes a registered environment, runs its scripted policy
(:mod:`mjbem.envs.policies`) for one episode, writes the rendered episode (``out/episode.mp4``,
the force trace beside the video) where a GL backend exists, and prints the force trace summary
and the per-step timings. ``python -m mjbem.envs.rollout`` (or ``python -m mjbem --env ID``) runs it from the command line.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["run_episode", "main"]


def _summary_line(name, values, unit, scale=1.0, fmt=".3g"):
    v = np.asarray(values, dtype=float) * scale
    if v.size == 0:
        return f"  {name}: none"
    return (f"  {name}: median {np.median(v):{fmt}} {unit}, p90 {np.percentile(v, 90):{fmt}}, "
            f"max {v.max():{fmt}}")


def run_episode(env_id: str = "mjbem/Palpation-v0", *, seed: int = 0, steps: int | None = None,
                video: str | Path | None = "out/episode.mp4", width: int = 480, height: int = 480,
                out=None) -> dict:
    """Run one scripted episode and report it.

    Parameters
    ----------
    env_id : str
        A registered id (``mjbem/Palpation-v0``, ``mjbem/Retraction-v0``,
        ``mjbem/TraceForce-v0``).
    seed : int
        Reset seed (target, start, material).
    steps : int, optional
        Stop after this many steps (default: the episode's length).
    video : str or path, optional
        MP4 to write (None: no video). Skipped, with the reason printed, where MuJoCo has no
        GL backend (set ``MUJOCO_GL=egl`` or ``osmesa`` before MuJoCo is imported).
    width, height : int
        Video frame size (pixels); the force plot is added beside it.
    out : file, optional
        Where the report goes (default: the current ``sys.stdout``).

    Returns
    -------
    dict
        ``steps``, ``success``, ``terminated``, ``return``, ``forces`` ((k,) N, magnitude
        after each step), ``times`` ((k,) s), ``timings`` (per-step seconds: ``physics_s``,
        ``mujoco_s``, ``organs_s``, ``env_s``, ``render_s`` arrays), ``steps_per_s``
        (without rendering), ``video`` (path or None), ``info`` (the last step's info).
    """
    out = sys.stdout if out is None else out
    from . import make
    from .policies import scripted_policy
    from .video import ForcePanel, gl_available, side_by_side, write_video

    if steps is not None and (not isinstance(steps, (int, np.integer)) or steps < 1):
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    render, why = (gl_available() if video is not None else (False, "no video asked"))
    env = make(env_id, render_mode="rgb_array" if render else None, width=width, height=height)
    u = env.unwrapped
    policy = scripted_policy(env_id)
    limit = env.spec.max_episode_steps if steps is None else min(steps, env.spec.max_episode_steps)

    obs, info = env.reset(seed=seed)
    frames = [env.render()] if render else []
    forces, times, total = [], [], 0.0
    timings = {k: [] for k in ("physics_s", "mujoco_s", "organs_s", "env_s", "render_s")}
    terminated = truncated = False
    wall = 0.0
    for k in range(limit):
        t0 = time.perf_counter()
        obs, reward, terminated, truncated, info = env.step(policy(env))
        wall += time.perf_counter() - t0
        total += reward
        forces.append(float(info["force"]))
        times.append((k + 1) * u.control_dt)
        if render:
            frames.append(env.render())
        for key in timings:
            timings[key].append(u.timings.get(key, 0.0))
        if terminated or truncated:
            break
    env.close()
    n = len(forces)
    forces_a, times_a = np.asarray(forces), np.asarray(times)
    timings_a = {key: np.asarray(v) for key, v in timings.items()}

    written = None
    if render and frames:
        target = info.get("target_force")
        limit_force = getattr(u, "max_force", None) or getattr(u, "tear_force", None)
        panel = ForcePanel(np.r_[0.0, times_a], np.r_[0.0, forces_a], height, width,
                           target=target, limit=limit_force, title=f"{env_id}: |F| on the instrument")
        written = write_video(video, (side_by_side(f, panel.frame(i)) for i, f in enumerate(frames)),
                              fps=env.metadata["render_fps"])

    # ---- report ----------------------------------------------------------------------------
    p = lambda *a: print(*a, file=out)  # noqa: E731
    p(f"mjbem episode: {env_id}, seed {seed}, scripted policy {type(policy).__name__}")
    mats = ", ".join(f"{o} E {m.young_modulus / 1e3:.1f} kPa k {m.stiffness:.1f} 1/s^2 d {m.damping:.2f} 1/s"
                     for o, m in u._task["materials"].items())
    p(f"  scene: {u.scene_name}, timestep {u.timestep * 1e3:g} ms x {u.frame_skip} per "
      f"{u.control_dt * 1e3:g} ms step; material: {mats}")
    outcome = ("success" if info.get("is_success") else
               "tissue damage (force limit)" if info.get("tissue_damage") else
               "time limit" if truncated or n == limit else "ended")
    p(f"  {n} steps ({n * u.control_dt:.2f} s simulated): {outcome}; return {total:.2f}")
    contact = np.flatnonzero(forces_a > 0)
    if contact.size:
        first = contact[0]
        p(f"  force: first contact at {times_a[first]:.2f} s, max {forces_a.max():.3f} N, "
          f"final {forces_a[-1]:.3f} N" + (f", target {info['target_force']:.3f} N" if "target_force" in info else ""))
        if "target_force" in info:
            hold = forces_a[first:]
            late = hold[len(hold) // 2:]
            err = np.abs(late - info["target_force"]) / info["target_force"]
            p(f"  force over the second half of the contact: mean {late.mean():.3f} N, "
              f"mean |F - F*| / F* {err.mean() * 100:.1f} %, peak-to-peak {np.ptp(late):.3f} N")
    else:
        p("  force: no contact")
    terms = {k[7:]: v for k, v in info.items() if k.startswith("reward_")}
    p("  last step's reward terms: " + ", ".join(f"{k} {v:+.3f}" for k, v in terms.items()))
    p("  per-step timings (one env step = "
      f"{u.frame_skip} MuJoCo steps with the organ update):")
    p(_summary_line("physics (MuJoCo + organs)", timings_a["physics_s"], "ms", 1e3))
    p(_summary_line("  of which MuJoCo", timings_a["mujoco_s"], "ms", 1e3))
    p(_summary_line("  of which organs", timings_a["organs_s"], "ms", 1e3))
    p(_summary_line("env (action, reward, observation)", timings_a["env_s"], "ms", 1e3))
    if render:
        p(_summary_line(f"render {width}x{height}", timings_a["render_s"], "ms", 1e3))
    p(f"  {n / max(wall, 1e-12):.0f} env steps/s wall clock (policy and rendering excluded: "
      f"{n / max(timings_a['physics_s'].sum() + timings_a['env_s'].sum(), 1e-12):.0f} steps/s)")
    if written is not None:
        p(f"  video: {written} ({len(frames)} frames, {env.metadata['render_fps']} fps, force plot beside)")
    elif video is not None:
        p(f"  video: not written, no GL backend ({why})")
    return {"steps": n, "success": bool(info.get("is_success")), "terminated": bool(terminated),
            "return": total, "forces": forces_a, "times": times_a, "timings": timings_a,
            "steps_per_s": n / max(timings_a["physics_s"].sum() + timings_a["env_s"].sum(), 1e-12),
            "video": written, "info": info}


def main(argv=None) -> int:
    from . import ENVIRONMENTS

    parser = argparse.ArgumentParser(prog="python -m mjbem.envs.rollout", description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="mjbem/Palpation-v0", choices=sorted(ENVIRONMENTS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=None, help="stop after N steps")
    parser.add_argument("--video", default="out/episode.mp4", help="MP4 path ('' for none)")
    args = parser.parse_args(argv)
    run_episode(args.env, seed=args.seed, steps=args.steps, video=args.video or None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
