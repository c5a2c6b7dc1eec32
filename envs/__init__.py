"""Gymnasium environments on mjbem scenes: ``import mjbem.envs`` registers them.

- ``mjbem/Palpation-v0`` (200 steps, 4 s): bring the probe to a point on the liver and hold
  a target contact force (:mod:`mjbem.envs.palpation`);
- ``mjbem/Retraction-v0`` (250 steps, 5 s): grasp the liver's edge and lift it until a
  target on the kidney beneath is visible to the endoscope (:mod:`mjbem.envs.retraction`);
- ``mjbem/TraceForce-v0`` (400 steps, 8 s): trace a path over the liver at a constant force
  (:mod:`mjbem.envs.trace`).

One step is 20 ms of simulated time; the scenes are the project's ``models/scenes``.

Use::

    import gymnasium as gym
    import mjbem.envs  # noqa: F401  (registers the ids)

    env = gym.make("mjbem/Palpation-v0", render_mode="rgb_array")
    obs, info = env.reset(seed=0)

In a fresh process (a vector-env worker started with ``spawn``) use the spec
(``gym.make_vec`` does) or the ``"mjbem.envs:mjbem/Palpation-v0"`` form, which imports this
package first. Every task is a small class on :class:`~mjbem.envs.base.OrganEnv`; its module
documents the action, observation, reward terms and episode. Offscreen rendering needs
``MUJOCO_GL=egl`` (or ``osmesa``) before MuJoCo is first imported; on Linux without a display
this package sets ``MUJOCO_GL`` (EGL, else OSMesa) when it is unset and MuJoCo is not yet
imported (:func:`mjbem.gl.select_backend`).
"""

from __future__ import annotations

from mjbem.gl import select_backend

select_backend()        # before anything imports MuJoCo: EGL, else OSMesa, on a headless machine

from mjbem._optional import require  # noqa: E402

require("gymnasium", "gym")

__all__ = ["ENVIRONMENTS", "register_envs", "make"]

#: id -> (entry point, max_episode_steps).
ENVIRONMENTS = {
    "mjbem/Palpation-v0": ("mjbem.envs.palpation:PalpationEnv", 200),
    "mjbem/Retraction-v0": ("mjbem.envs.retraction:RetractionEnv", 250),
    "mjbem/TraceForce-v0": ("mjbem.envs.trace:TraceForceEnv", 400),
}


def register_envs() -> None:
    """Register the mjbem ids with Gymnasium (idempotent; the entry point calls it)."""
    import gymnasium

    for env_id, (entry_point, steps) in ENVIRONMENTS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point, max_episode_steps=steps,
                               disable_env_checker=False)


def make(env_id: str, **kwargs):
    """``gymnasium.make`` for an mjbem id (registers first); a short name such as
    ``"Palpation-v0"`` gets the ``mjbem/`` namespace."""
    import gymnasium

    register_envs()
    if "/" not in env_id:
        env_id = f"mjbem/{env_id}"
    if env_id not in ENVIRONMENTS:
        raise ValueError(f"unknown environment {env_id!r}; registered: {sorted(ENVIRONMENTS)}")
    return gymnasium.make(env_id, **kwargs)


def __getattr__(name):
    lazy = {"PalpationEnv": "palpation", "PalpationReward": "palpation",
            "RetractionEnv": "retraction", "RetractionReward": "retraction",
            "TraceForceEnv": "trace", "TraceForceReward": "trace",
            "OrganEnv": "base", "MaterialRanges": "base", "run_episode": "episode"}
    if name in lazy:
        import importlib

        return getattr(importlib.import_module(f".{lazy[name]}", __name__), name)
    raise AttributeError(f"module 'mjbem.envs' has no attribute {name!r}")


register_envs()
