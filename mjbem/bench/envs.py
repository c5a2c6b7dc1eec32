"""Gymnasium environments: steps/s on one core, render frames/s, vector-env memory per worker.

For each registered environment: env steps per second in one process pinned to one core, without
rendering, driven by its scripted policy (approach and contact phases, the policy's own time
excluded, after one untimed warm-up episode) and by uniform random actions; frames per second of ``render()`` at 480 x 480 while
the organ deforms (mesh upload included). Then ``gymnasium.vector.AsyncVectorEnv`` with 1 and 8
workers of ``mjbem/Palpation-v0``: resident memory of each worker (RSS; PSS and USS from
``/proc/<pid>/smaps_rollup``), and how much of it is the compliance operators memory-mapped from
the cache (``/proc/<pid>/smaps`` mappings of the cache files: their RSS is what each worker
sees, their PSS what it costs when the pages are shared), with the vector env's steps/s.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

PALPATION = "mjbem/Palpation-v0"
#: The issue's figures: env steps/s for palpation at 20 ms per step (goal, aim).
GOAL_STEPS_PER_S, AIM_STEPS_PER_S = 250, 500


def add_arguments(parser) -> None:
    parser.add_argument("--env", action="append", default=None,
                        help="environment id (repeatable; default: all registered)")
    parser.add_argument("--steps", type=int, default=400, help="timed env steps per environment")
    parser.add_argument("--render-steps", type=int, default=40, help="timed 480x480 frames")
    parser.add_argument("--workers", default="1,8", help="vector-env worker counts, e.g. 1,8")
    parser.add_argument("--vector-steps", type=int, default=150,
                        help="vector-env steps timed (scripted: the probe reaches the organ after ~90)")
    parser.add_argument("--context", default=None, choices=[None, "fork", "spawn", "forkserver"],
                        help="multiprocessing start method of the workers (default: the platform's)")
    parser.add_argument("--quick", action="store_true",
                        help="palpation only, 60 steps, 5 frames, workers 1,2")


# ---------------------------------------------------------------------------------------------
# memory of a process
# ---------------------------------------------------------------------------------------------


def process_memory(pid: int, mapped_under: str | None = None) -> dict:
    """Memory of a process in bytes: ``rss``, ``pss``, ``uss`` (private clean + dirty), and the
    ``rss`` / ``pss`` of its mappings of files under ``mapped_under`` (``mapped_rss``,
    ``mapped_pss``). Linux only; missing figures are NaN."""
    out = dict.fromkeys(("rss", "pss", "uss", "mapped_rss", "mapped_pss"), float("nan"))
    try:
        fields = {}
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]:
            key, value = line.split(":", 1)
            fields[key.strip()] = int(value.split()[0]) * 1024
        out["rss"], out["pss"] = fields.get("Rss", np.nan), fields.get("Pss", np.nan)
        out["uss"] = fields.get("Private_Clean", 0) + fields.get("Private_Dirty", 0)
    except OSError:
        try:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    out["rss"] = int(line.split()[1]) * 1024
        except OSError:
            pass
    if mapped_under:
        try:
            rss = pss = 0
            inside = False
            for line in Path(f"/proc/{pid}/smaps").read_text().splitlines():
                head = line.split()
                if head and "-" in head[0] and len(head) >= 5 and ":" not in head[0]:
                    inside = len(head) >= 6 and head[-1].startswith(mapped_under)
                elif inside and line.startswith("Rss:"):
                    rss += int(head[1]) * 1024
                elif inside and line.startswith("Pss:"):
                    pss += int(head[1]) * 1024
            out["mapped_rss"], out["mapped_pss"] = rss, pss
        except OSError:
            pass
    return out


# ---------------------------------------------------------------------------------------------
# single-process timings
# ---------------------------------------------------------------------------------------------


def _pin_to_one_core():
    try:
        cpu = sorted(os.sched_getaffinity(0))[0]
        before = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {cpu})
        return before
    except (AttributeError, OSError):
        return None


def time_env(env_id: str, steps: int, render_steps: int) -> dict:
    """Steps/s (scripted and random actions, no rendering) and 480x480 frames/s of one env."""
    import gymnasium as gym

    from mjbem.envs.policies import scripted_policy

    env = gym.make(env_id, render_mode="rgb_array", width=480, height=480)
    u = env.unwrapped
    policy = scripted_policy(env_id)
    result = {}
    env.reset(seed=1)                               # warm-up episode, not timed (lazy builds, JIT)
    for _ in range(env.spec.max_episode_steps):
        _, _, term, trunc, _ = env.step(policy(env))
        if term or trunc:
            break
    for mode in ("scripted", "random"):
        rng = np.random.default_rng(0)
        env.reset(seed=0)
        spent, physics, organs, envs_s, n = 0.0, 0.0, 0.0, 0.0, 0
        per_step, touching = [], []
        for _ in range(steps):
            a = policy(env) if mode == "scripted" else rng.uniform(-1, 1, env.action_space.shape)
            t0 = time.perf_counter()
            _, _, term, trunc, info = env.step(a)
            dt = time.perf_counter() - t0
            spent += dt
            physics += u.timings["physics_s"]
            organs += u.timings["organs_s"]
            envs_s += u.timings["env_s"]
            per_step.append(dt)
            touching.append(info.get("force", 0.0) > 0)
            n += 1
            if term or trunc:
                env.reset()
        per_step, touching = np.asarray(per_step), np.asarray(touching)
        rate = lambda sel: float(sel.sum() / per_step[sel].sum()) if sel.any() else float("nan")  # noqa: E731
        result[mode] = {"steps_per_s": n / spent, "physics_ms": physics / n * 1e3,
                        "organs_ms": organs / n * 1e3, "env_ms": envs_s / n * 1e3,
                        "contact_fraction": float(touching.mean()),
                        "contact_steps_per_s": rate(touching), "free_steps_per_s": rate(~touching)}
    # rendering while the organ deforms: scripted steps, a frame each
    env.reset(seed=0)
    for _ in range(min(steps, 120)):               # reach contact first
        _, _, term, trunc, info = env.step(policy(env))
        if info.get("force", 0) > 0 or term or trunc:
            break
    env.render()                                    # context creation not timed
    times = []
    for _ in range(render_steps):
        _, _, term, trunc, _ = env.step(policy(env))
        t0 = time.perf_counter()
        env.render()
        times.append(time.perf_counter() - t0)
        if term or trunc:
            env.reset()
    result["render_fps"] = 1.0 / float(np.median(times)) if times else float("nan")
    result["frame_skip"] = u.frame_skip
    result["timestep_ms"] = u.timestep * 1e3
    env.close()
    return result


# ---------------------------------------------------------------------------------------------
# vector envs
# ---------------------------------------------------------------------------------------------


def _bench_env(env_id: str):
    """A worker's environment: the env driven by its scripted policy (the actions sent by the
    vector env are replaced), so that the workers press on the organ as in an episode."""
    import gymnasium as gym

    from mjbem.envs import make
    from mjbem.envs.policies import scripted_policy

    class ScriptedActions(gym.ActionWrapper):
        def __init__(self, env):
            super().__init__(env)
            self.policy = scripted_policy(env_id)

        def action(self, action):
            return self.policy(self.env)

        def touch_operators(self) -> int:
            """Read every page of the organs' compliance operators once; returns bytes read."""
            total = 0
            for h in self.env.unwrapped.plugin.organs.values():
                for op in {id(o): o for o in (h.organ.compliance, h.organ.response) if o is not None}.values():
                    unit = op.unit_operator
                    float(np.asarray(unit).reshape(-1)[:: max(1, 1024 // unit.itemsize)].sum())
                    total += unit.nbytes
            return total

    return ScriptedActions(make(env_id))


def measure_vector(env_id: str, workers: int, steps: int, context=None) -> dict:
    """Memory of each worker of an ``AsyncVectorEnv`` (after ``steps`` scripted steps, and after
    every worker has read its whole operators once) and its steps/s."""
    import functools

    import gymnasium as gym

    from mjbem.bem.cache import cache_dir

    t0 = time.perf_counter()
    vec = gym.vector.AsyncVectorEnv([functools.partial(_bench_env, env_id)] * workers, context=context)
    try:
        vec.reset(seed=list(range(workers)))
        started = time.perf_counter() - t0
        zero = np.zeros(vec.action_space.shape, np.float32)
        t0 = time.perf_counter()
        for _ in range(steps):
            vec.step(zero)
        rate = steps * workers / (time.perf_counter() - t0)
        root = str(cache_dir().resolve())
        stepped = [process_memory(p.pid, root) for p in vec.processes]
        touched_bytes = vec.call("touch_operators")
        touched = [process_memory(p.pid, root) for p in vec.processes]
    finally:
        vec.close()
    return {"workers": workers, "start_s": started, "steps_per_s": rate, "memory": stepped,
            "memory_touched": touched, "operator_bytes": int(touched_bytes[0])}


def _mb(x):
    return float("nan") if x is None or not np.isfinite(x) else x / 2**20


def main(args) -> int:
    os.environ.setdefault("MJBEM_QUIET", "1")
    import mjbem.envs  # noqa: F401  (registers, sets MUJOCO_GL headless)
    from mjbem.envs import ENVIRONMENTS

    ids = args.env or ([PALPATION] if args.quick else sorted(ENVIRONMENTS))
    steps, render_steps = (60, 5) if args.quick else (args.steps, args.render_steps)
    workers = [1, 2] if args.quick else [int(w) for w in str(args.workers).split(",") if w]
    vector_steps = 10 if args.quick else args.vector_steps

    before = _pin_to_one_core()
    print("environment steps/s, one process pinned to one core, no rendering "
          "(20 ms simulated per env step); frames/s of render() at 480x480:")
    print(f"{'environment':<22} {'dt x skip':>10} {'scripted':>9} {'touching':>9} {'free':>6} "
          f"{'random':>7} {'physics':>8} {'organs':>7} {'env':>6} {'contact':>8} {'frames/s':>9}")
    rows = {}
    for env_id in ids:
        r = time_env(env_id, steps, render_steps)
        rows[env_id] = r
        s = r["scripted"]
        print(f"{env_id:<22} {r['timestep_ms']:>5g} ms x{r['frame_skip']:<2} "
              f"{s['steps_per_s']:>9.0f} {s['contact_steps_per_s']:>9.0f} {s['free_steps_per_s']:>6.0f} "
              f"{r['random']['steps_per_s']:>7.0f} "
              f"{s['physics_ms']:>6.2f}ms {s['organs_ms']:>5.2f}ms {s['env_ms']:>4.2f}ms "
              f"{s['contact_fraction'] * 100:>7.0f}% {r['render_fps']:>9.1f}")
    print("  scripted / random: env steps/s (policy time excluded); touching / free: scripted "
          "steps/s over the steps with / without organ contact; physics, organs, env: ms per "
          "env step (scripted), organs = the mjbem plugin's share of physics; contact: share of "
          "scripted steps touching the organ")
    if PALPATION in rows:
        got = rows[PALPATION]["scripted"]["steps_per_s"]
        touch = rows[PALPATION]["scripted"]["contact_steps_per_s"]
        verdict = ("aim met" if got >= AIM_STEPS_PER_S else "goal met" if got >= GOAL_STEPS_PER_S
                   else "goal NOT met")
        print(f"  palpation: {got:.0f} steps/s over a scripted episode ({touch:.0f} while "
              f"pressing) against the goal {GOAL_STEPS_PER_S} (aim {AIM_STEPS_PER_S}): {verdict}")
    if before is not None:
        os.sched_setaffinity(0, before)

    print(f"\nAsyncVectorEnv of {PALPATION}, {os.cpu_count()} CPUs, start method "
          f"{args.context or 'default'}: memory per worker (MiB)")
    print(f"{'workers':>7} {'state':>10} {'start s':>8} {'steps/s':>8} {'RSS':>7} {'PSS':>7} "
          f"{'USS':>7} {'op. RSS':>8} {'op. PSS':>8} {'sum RSS':>8} {'sum PSS':>8}")
    for w in workers:
        v = measure_vector(PALPATION, w, vector_steps, context=args.context)
        for state, mem in (("stepped", v["memory"]), ("ops read", v["memory_touched"])):
            mean = {k: np.mean([m[k] for m in mem]) for k in mem[0]}
            print(f"{w:>7} {state:>10} {v['start_s']:>8.1f} {v['steps_per_s']:>8.0f} "
                  f"{_mb(mean['rss']):>7.1f} {_mb(mean['pss']):>7.1f} {_mb(mean['uss']):>7.1f} "
                  f"{_mb(mean['mapped_rss']):>8.1f} {_mb(mean['mapped_pss']):>8.1f} "
                  f"{_mb(np.sum([m['rss'] for m in mem])):>8.1f} {_mb(np.sum([m['pss'] for m in mem])):>8.1f}")
        print(f"{'':>7} (operators of one worker: {_mb(v['operator_bytes']):.1f} MiB)")
    print("  MiB. RSS / PSS / USS: mean per worker (USS: private to it); op.: the worker's "
          "mappings of the compliance cache files; sum: all workers. 'stepped': after the scripted "
          "steps (contact: only touched rows are paged in); 'ops read': after each worker read "
          "all its operators once. Shared operators show as op. PSS = op. RSS / workers.")
    return 0
