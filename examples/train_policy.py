"""Train a PPO policy (stable-baselines3) on ``mjbem/Palpation-v0`` for a short budget.

One environment, observations and rewards normalized (``VecNormalize``), a 64 x 64 MLP. Every
finished training episode's return and outcome are logged; at the end the policy is evaluated
deterministically on ``--eval`` fresh seeds, and ``learning_curve.png`` shows the training
returns (with a moving average), the success rate, and the evaluation's force traces beside
the scripted controller's.

Needs the ``rl`` extra: ``pip install 'mjbem[rl]'`` (stable-baselines3 and a CPU build of
torch: ``pip install torch --index-url https://download.pytorch.org/whl/cpu``).

Usage::

    python examples/train_policy.py                      # 80 000 steps (about 7 min here)
    python examples/train_policy.py --timesteps 200000
    python examples/train_policy.py --quick              # 256 steps: checks the pipeline
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import mjbem.envs  # noqa: E402
from mjbem._optional import require  # noqa: E402

ENV_ID = "mjbem/Palpation-v0"


class PalpationTraining:
    """PPO on the palpation task.

    Parameters
    ----------
    seed : int
    n_steps, batch_size, epochs : int
        PPO's rollout length, minibatch size and epochs per update.
    learning_rate : float
    """

    def __init__(self, seed: int = 0, n_steps: int = 1024, batch_size: int = 64, epochs: int = 10,
                 learning_rate: float = 3e-4):
        sb3 = require("stable_baselines3", "rl")
        require("torch", "rl")
        import torch
        from stable_baselines3.common.monitor import Monitor
        from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

        torch.set_num_threads(1)
        self.seed = seed
        self.episodes: list = []                      # (timestep, return, success, tissue damage)
        log = self.episodes

        class Log(Monitor):
            def step(self, action):
                obs, r, term, trunc, info = super().step(action)
                if term or trunc:
                    log.append((self.get_total_steps(), float(info["episode"]["r"]),
                                bool(info.get("is_success")), bool(info.get("tissue_damage"))))
                return obs, r, term, trunc, info

        self.venv = VecNormalize(DummyVecEnv([lambda: Log(mjbem.envs.make(ENV_ID))]),
                                 norm_obs=True, norm_reward=True, clip_obs=10.0)
        self.venv.seed(seed)
        self.model = sb3.PPO("MlpPolicy", self.venv, n_steps=n_steps, batch_size=batch_size,
                             n_epochs=epochs, learning_rate=learning_rate, gamma=0.98,
                             gae_lambda=0.95, ent_coef=0.0, seed=seed, verbose=0,
                             policy_kwargs={"net_arch": [64, 64]}, device="cpu")

    def learn(self, timesteps: int) -> float:
        """Train for ``timesteps`` env steps; returns the wall-clock seconds."""
        t0 = time.perf_counter()
        self.model.learn(total_timesteps=int(timesteps))
        return time.perf_counter() - t0

    def step(self, env, obs):
        """The trained policy's deterministic action for a raw observation."""
        action, _ = self.model.predict(self.venv.normalize_obs(obs), deterministic=True)
        return action

    def evaluate(self, seeds) -> list[dict]:
        """Deterministic episodes on fresh seeds: return, success, and the force trace."""
        env = mjbem.envs.make(ENV_ID)
        out = []
        for s in seeds:
            obs, _ = env.reset(seed=int(s))
            total, forces, info = 0.0, [], {}
            while True:
                obs, r, term, trunc, info = env.step(self.step(env, obs))
                total += r
                forces.append(info["force"])
                if term or trunc:
                    break
            out.append({"seed": int(s), "return": total, "success": bool(info["is_success"]),
                        "tissue_damage": bool(info["tissue_damage"]),
                        "final_distance_mm": 1e3 * info["distance"],
                        "final_force_N": info["force"], "target_force_N": info["target_force"],
                        "forces": forces})
        env.close()
        return out


def scripted_baseline(seeds) -> list[dict]:
    from mjbem.envs.policies import ScriptedPalpation

    env, policy, out = mjbem.envs.make(ENV_ID), ScriptedPalpation(), []
    for s in seeds:
        env.reset(seed=int(s))
        total, forces = 0.0, []
        while True:
            _, r, term, trunc, info = env.step(policy(env))
            total += r
            forces.append(info["force"])
            if term or trunc:
                break
        out.append({"seed": int(s), "return": total, "success": bool(info["is_success"]),
                    "forces": forces, "target_force_N": info["target_force"]})
    env.close()
    return out


def plot(path: Path, episodes, evaluation, baseline) -> Path:
    require("matplotlib", "render")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    if episodes:
        t, ret, succ, dmg = (np.asarray(v) for v in zip(*episodes))
        axes[0].plot(t, ret, ".", ms=3, alpha=0.4, label="episode return")
        k = max(1, min(20, len(ret) // 5))
        if len(ret) >= k:
            axes[0].plot(t[k - 1:], np.convolve(ret, np.ones(k) / k, "valid"), lw=2,
                         label=f"moving mean ({k})")
        axes[1].plot(t[k - 1:], np.convolve(succ.astype(float), np.ones(k) / k, "valid"), label="success")
        axes[1].plot(t[k - 1:], np.convolve(dmg.astype(float), np.ones(k) / k, "valid"), label="force limit hit")
    if baseline:
        axes[0].axhline(np.mean([b["return"] for b in baseline]), color="k", ls="--", lw=1,
                        label="scripted controller")
    axes[0].set(xlabel="env steps", ylabel="return", title=f"PPO on {ENV_ID}")
    axes[0].legend(fontsize=7)
    axes[1].set(xlabel="env steps", ylabel="fraction of episodes", ylim=(-0.05, 1.05),
                title="training outcomes (moving mean)")
    axes[1].legend(fontsize=7)
    for i, e in enumerate(evaluation[:3]):
        tt = np.arange(1, len(e["forces"]) + 1) * 0.02
        axes[2].plot(tt, e["forces"], color=f"C{i}", label=f"PPO seed {e['seed']}")
        axes[2].axhline(e["target_force_N"], color=f"C{i}", ls=":", lw=0.8)
    for i, b in enumerate(baseline[:1]):
        tt = np.arange(1, len(b["forces"]) + 1) * 0.02
        axes[2].plot(tt, b["forces"], "k--", lw=1, label=f"scripted seed {b['seed']}")
    axes[2].set(xlabel="time (s)", ylabel="|F| (N)", title="evaluation force traces (dotted: targets)")
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=80_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval", type=int, default=5, help="evaluation episodes")
    parser.add_argument("--quick", action="store_true", help="256 steps, 1 evaluation episode")
    parser.add_argument("--out", default="out/train_policy")
    args = parser.parse_args(argv)
    if args.quick:
        trainer = PalpationTraining(args.seed, n_steps=128, batch_size=64, epochs=1)
        timesteps, n_eval = 256, 1
    else:
        trainer = PalpationTraining(args.seed)
        timesteps, n_eval = args.timesteps, args.eval
    wall = trainer.learn(timesteps)
    seeds = 10_000 + np.arange(n_eval)
    evaluation = trainer.evaluate(seeds)
    baseline = scripted_baseline(seeds[:1])
    out = Path(args.out)
    png = plot(out / "learning_curve.png", trainer.episodes, evaluation, baseline)
    summary = {
        "timesteps": timesteps, "wall_s": wall, "steps_per_s": timesteps / wall,
        "training_episodes": len(trainer.episodes),
        "eval_success_rate": float(np.mean([e["success"] for e in evaluation])),
        "eval_mean_return": float(np.mean([e["return"] for e in evaluation])),
        "eval_final_distance_mm": [round(e["final_distance_mm"], 2) for e in evaluation],
        "eval_final_force_N": [round(e["final_force_N"], 3) for e in evaluation],
        "eval_target_force_N": [round(e["target_force_N"], 3) for e in evaluation],
        "scripted_mean_return": float(np.mean([b["return"] for b in baseline])),
        "learning_curve": str(png),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    trainer.model.save(out / "ppo_palpation")
    print(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main(sys.argv[1:])
