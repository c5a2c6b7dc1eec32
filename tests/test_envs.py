"""The Gymnasium environments (issue 5): API checks, determinism, reset, pickling, vector envs.

Every registered id is checked; the environments are built once per module (a scene load costs
a few seconds: organ models, compliance operators memory-mapped from the cache).
"""

from __future__ import annotations

import copy
import pickle
import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

import mjbem.envs  # noqa: E402  (registers the ids)
from mjbem.envs import ENVIRONMENTS  # noqa: E402
from mjbem.envs.base import display_available  # noqa: E402

IDS = sorted(ENVIRONMENTS)
#: Tests that build extra environments (fresh, pickled, copied) or run whole episodes check one
#: id in the fast loop and the others with the slow tests (``-m slow``).
FAST_ID = "mjbem/Palpation-v0"
ONE_FAST = [pytest.param(i, marks=[] if i == FAST_ID else [pytest.mark.slow]) for i in IDS]
#: Steps of the determinism and random-action checks.
N_STEPS = 25
RANDOM_STEPS = 60


def _class(env_id):
    return gym.registry[env_id].entry_point


@pytest.fixture(scope="module")
def envs():
    """One rgb_array environment per id, built from its class (no spec: see test_check_env)."""
    import importlib

    built = {}
    for env_id in IDS:
        module, name = ENVIRONMENTS[env_id][0].split(":")
        built[env_id] = getattr(importlib.import_module(module), name)(render_mode="rgb_array")
    yield built
    for env in built.values():
        env.close()


def _rollout(env, seed, steps=N_STEPS, action_seed=0):
    """Observations, rewards, terminations and infos of ``steps`` random actions from reset."""
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(action_seed)
    out = [(np.asarray(obs).copy(), 0.0, False, info)]
    for _ in range(steps):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        obs, r, term, trunc, info = env.step(a)
        out.append((np.asarray(obs).copy(), r, term, info))
        if term:
            break
    return out


def _same(a, b):
    """Bit-for-bit equality of two rollouts (NaN-free: equal bytes)."""
    assert len(a) == len(b), f"rollout lengths {len(a)} != {len(b)}"
    for k, ((oa, ra, ta, ia), (ob, rb, tb, ib)) in enumerate(zip(a, b)):
        assert oa.tobytes() == ob.tobytes(), f"observation differs at step {k}: {oa - ob}"
        assert ra == rb and ta == tb, f"reward / termination differs at step {k}: {ra} {rb}"
        for key in ia:
            va, vb = np.asarray(ia[key]), np.asarray(ib[key])
            assert va.tobytes() == vb.tobytes(), f"info[{key!r}] differs at step {k}: {va} {vb}"


def _warnings(env):
    return {i: int(w.number) for i, w in enumerate(env.unwrapped.data.warning) if w.number}


# ---------------------------------------------------------------------------------------------


def test_registered_with_episode_lengths():
    for env_id, (entry, steps) in ENVIRONMENTS.items():
        spec = gym.spec(env_id)
        assert spec.entry_point == entry and spec.max_episode_steps == steps, spec
    assert {"mjbem/Palpation-v0", "mjbem/Retraction-v0", "mjbem/TraceForce-v0"} <= set(IDS)


@pytest.mark.parametrize("env_id", IDS)
def test_check_env(envs, env_id):
    """Gymnasium's checker, including its render check in rgb_array mode (the env is built from
    its class: with a spec the checker would also build a ``human`` env, which needs a display)."""
    from gymnasium.utils.env_checker import check_env

    env = envs[env_id]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    messages = [str(w.message) for w in caught if "alternative render modes" not in str(w.message)]
    assert not messages, messages
    frame = env.render()
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8 and frame.std() > 5


@pytest.mark.parametrize("env_id", IDS)
def test_make_and_spaces(env_id):
    env = gym.make(env_id)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert env.action_space.low.min() == -1 and env.action_space.high.max() == 1
    names = env.unwrapped.observation_names
    assert sum(n for _, n, _ in names) == env.observation_space.shape[0]
    assert env.spec.max_episode_steps == ENVIRONMENTS[env_id][1]
    assert env.metadata["render_fps"] == round(1 / env.unwrapped.control_dt)
    assert env.unwrapped.frame_skip * env.unwrapped.timestep == pytest.approx(0.02)
    env.close()


@pytest.mark.parametrize("env_id", ONE_FAST)
def test_same_seed_same_episode(envs, env_id):
    """Same seed, same actions: identical observations, rewards and infos, bit for bit, also
    after an episode with another seed and in a second, fresh environment."""
    env = envs[env_id]
    first = _rollout(env, seed=7)
    _rollout(env, seed=8)
    again = _rollout(env, seed=7)
    _same(first, again)
    fresh = gym.make(env_id).unwrapped
    _same(first, _rollout(fresh, seed=7))
    fresh.close()


@pytest.mark.parametrize("env_id", IDS)
def test_seed_varies_the_task(envs, env_id):
    env = envs[env_id].unwrapped
    tasks = []
    for seed in (1, 2):
        env.reset(seed=seed)
        t = env._task
        tasks.append((np.asarray(t["start"][env.instruments[0].name]),
                      {o: m.young_modulus for o, m in t["materials"].items()}))
    assert not np.array_equal(tasks[0][0], tasks[1][0]), "instrument start does not vary"
    assert tasks[0][1] != tasks[1][1], "material does not vary"
    for E in tasks[0][1].values():
        assert 100e3 <= E <= 110e3


@pytest.mark.parametrize("env_id", IDS)
def test_reset_restores_exactly(envs, env_id):
    """After pressing into the organ, reset puts every particle back on its rest position bit
    for bit, with zero velocity, and MuJoCo's state equals a fresh reset's."""
    env = envs[env_id].unwrapped
    env.reset(seed=3)
    qpos0, qvel0, mocap0 = env.data.qpos.copy(), env.data.qvel.copy(), env.data.mocap_pos.copy()
    from mjbem.envs.policies import scripted_policy

    policy = scripted_policy(env_id)
    for _ in range(100):
        *_, term, _, _ = env.step(policy(env))
        if term:
            break
    moved = any(not np.array_equal(h.organ.particle_positions, h.organ.rest_positions)
                for h in env.plugin.organs.values())
    assert moved, "the instrument never deformed the organ"
    env.reset(seed=3)
    for h in env.plugin.organs.values():
        assert np.array_equal(h.organ.particle_positions, h.organ.rest_positions)
        assert not np.any(h.organ.particle_velocities)
        assert not h.coupling.grasps
    assert np.array_equal(env.data.qpos, qpos0) and np.array_equal(env.data.qvel, qvel0)
    assert np.array_equal(env.data.mocap_pos, mocap0)
    for s in env.force_sensors:
        assert not np.any(env.data.sensor(s).data)


@pytest.mark.parametrize("env_id", ONE_FAST)
def test_pickle_and_deepcopy(envs, env_id):
    """A pickled environment comes back as a fresh one with the same random stream."""
    env = envs[env_id]
    env.reset(seed=11)
    clone = pickle.loads(pickle.dumps(env))
    twin = copy.deepcopy(env)
    a = _rollout(env, seed=None, steps=5)
    b = _rollout(clone, seed=None, steps=5)
    c = _rollout(twin, seed=None, steps=5)
    _same(a, b)
    _same(a, c)
    clone.close()
    twin.close()


@pytest.mark.parametrize("env_id", IDS)
def test_random_actions_without_mujoco_warnings(envs, env_id):
    env = envs[env_id]
    rng = np.random.default_rng(5)
    env.reset(seed=5)
    for k in range(RANDOM_STEPS):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, env.action_space.shape))
        assert np.all(np.isfinite(obs)) and np.isfinite(r), (k, obs, r)
        assert env.observation_space.contains(obs)
        terms = {key: v for key, v in info.items() if key.startswith("reward_")}
        assert terms and sum(terms.values()) == pytest.approx(r), (terms, r)
        assert not _warnings(env), f"MuJoCo warnings {_warnings(env)} at step {k}"
        if term:
            env.reset()


@pytest.mark.slow  # three worker processes, each loading the scene
def test_vector_env_workers():
    """gymnasium.make in AsyncVectorEnv worker processes (what RL libraries do)."""
    vec = gym.vector.AsyncVectorEnv([lambda: gym.make("mjbem/Palpation-v0")] * 2)
    try:
        obs, info = vec.reset(seed=[0, 1])
        assert obs.shape == (2, vec.single_observation_space.shape[0])
        assert not np.array_equal(obs[0], obs[1])
        for _ in range(3):
            obs, r, term, trunc, info = vec.step(vec.action_space.sample())
        assert np.all(np.isfinite(obs)) and r.shape == (2,)
        single = gym.make("mjbem/Palpation-v0")
        o0, _ = single.reset(seed=0)
        vec2 = gym.make_vec("mjbem/Palpation-v0", num_envs=1, vectorization_mode="async")
        ov, _ = vec2.reset(seed=0)
        assert ov[0].tobytes() == o0.tobytes()
        vec2.close()
    finally:
        vec.close()


def test_image_and_surface_observations():
    from gymnasium.utils.env_checker import check_env

    from mjbem.envs.palpation import PalpationEnv

    env = PalpationEnv(image_observation=True, image_size=32, surface_features=8,
                       render_mode="rgb_array")
    assert isinstance(env.observation_space, gym.spaces.Dict)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs["pixels"].shape == (32, 32, 3) and obs["pixels"].dtype == np.uint8
    names = dict((n, k) for n, k, _ in env.observation_names)
    assert names["surface_displacement"] == 24
    assert not np.any(obs["state"][-24:])
    press = np.array([0, 0, -1], np.float32)
    for _ in range(150):  # 0.4 mm per step at full action; the tip meets the liver after ~65 steps
        obs, _, term, _, info = env.step(press)
        if info["force"] > 0.5 or term:
            break
    # The particles follow the BEM targets through the spring layer (time constant of some
    # tenths of a second): hold the probe still for 10 control steps (0.2 s) before reading them.
    for _ in range(10):
        obs, _, _, _, info = env.step(np.zeros(3, np.float32))
    # The observed block is the organ's own displacement of those particles (float32 of it) ...
    np.testing.assert_allclose(obs["state"][-24:], env.surface_displacements().ravel(),
                               rtol=1e-6, atol=1e-9)
    # ... and the press moved them: the BEM compliance is dense, so every free particle moves
    # under the probe's force. Kelvin's point-force solution gives |u| ~ F (1 + nu)(3 - 4 nu) /
    # (8 pi E (1 - nu) r); at 0.5 N, E = 110 kPa (the top of the task's range) and r = 10 cm (the
    # nearest of 8 particles spread over the liver is closer) that is ~5e-6 m, of which the
    # particles have covered a good part after 0.2 s: 1e-6 m is a floor an unmoved (or
    # unobserved) surface cannot reach.
    assert info["force"] > 0.5, info["force"]
    assert np.abs(obs["state"][-24:]).max() > 1e-6, obs["state"][-24:]
    # The camera sees the scene (a blank frame has zero spread).
    assert obs["pixels"].std() > 5
    env.close()


def test_bad_arguments_raise_clear_errors():
    from mjbem.envs.palpation import PalpationEnv

    with pytest.raises(ValueError, match="width"):
        PalpationEnv(width=0)
    with pytest.raises(ValueError, match="timestep"):
        PalpationEnv(timestep=0.003)
    with pytest.raises(ValueError, match="camera"):
        PalpationEnv(camera="nope")
    with pytest.raises(ValueError, match="target_force"):
        PalpationEnv(target_force=(2.0, 1.0))
    with pytest.raises(ValueError, match="render_mode"):
        PalpationEnv(render_mode="video")
    with pytest.raises(ValueError, match="unknown scene"):
        PalpationEnv(scene="nope")
    env = PalpationEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0, 0]))
    env.close()


@pytest.mark.skipif(display_available(), reason="a display exists: human mode may open")
def test_human_mode_fails_clearly_without_display():
    from mjbem.envs.palpation import PalpationEnv

    with pytest.raises(RuntimeError, match="display"):
        PalpationEnv(render_mode="human")


#: Seeds the scripted policies are run on, and how many must succeed. Retraction's grasp is the
#: hardest contact problem (a jaw closing on a rounded, 2 cm thick border): most seeds succeed.
POLICY_SEEDS = {"mjbem/Palpation-v0": ((0, 1), 2), "mjbem/TraceForce-v0": ((0, 1), 2),
                "mjbem/Retraction-v0": ((1, 2, 3, 4, 5, 0), 3)}


@pytest.mark.parametrize("env_id", ONE_FAST)
def test_scripted_policy_solves_the_task(env_id):
    from mjbem.envs.policies import scripted_policy

    env = gym.make(env_id)
    policy = scripted_policy(env_id)
    seeds, needed = POLICY_SEEDS[env_id]
    outcomes = {}
    for seed in seeds:
        env.reset(seed=seed)
        info = {}
        for _ in range(ENVIRONMENTS[env_id][1]):
            *_, term, trunc, info = env.step(policy(env))
            if term or trunc:
                break
        outcomes[seed] = (bool(info["is_success"]), bool(info["tissue_damage"]),
                          round(float(info["force"]), 3))
        if sum(o[0] for o in outcomes.values()) >= needed:
            break
    successes = sum(o[0] for o in outcomes.values())
    assert successes >= needed, f"(success, damage, final force N) per seed: {outcomes}"
    env.close()
