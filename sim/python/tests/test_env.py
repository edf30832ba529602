"""Tests of the Python binding of the kick environment (``marta_sim``) and its Gymnasium
wrappers: the Gymnasium API checker, seeding and determinism, the vector environment
against single environments, the info, termination and the errors.

Run after ``bash scripts/setup-python.sh`` (which builds the binding into .venv):
``.venv/bin/python -m pytest -q sim/python/tests``.
"""

import time
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import marta_sim
from marta_sim.gym_env import MartaKickEnv
from marta_sim.vector import MartaKickVectorEnv

TERM_KEYS = ["r_pose", "r_root", "r_vel", "r_ee", "r_com", "r_goal"]


def rollout(env, seed, steps, action_seed=7):
    """Reset with ``seed`` and step ``steps`` random actions (resetting when an episode
    ends); returns the observations, rewards and done flags."""
    rng = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    out = [obs.copy()]
    rewards, dones = [], []
    for _ in range(steps):
        a = rng.uniform(-1, 1, size=marta_sim.ACTION_SIZE).astype(np.float32)
        obs, r, term, trunc, _ = env.step(a)
        out.append(obs.copy())
        rewards.append(r)
        dones.append((term, trunc))
        if term or trunc:
            obs, _ = env.reset()
            out.append(obs.copy())
    return np.array(out), np.array(rewards), dones


def test_constants_match_the_native_classes():
    env = marta_sim.KickEnv()
    assert marta_sim.OBS_SIZE == env.obs_size == 103
    assert marta_sim.ACTION_SIZE == env.action_size == 25
    assert marta_sim.CRITIC_SIZE == env.critic_size == sum(s for _, s in env.critic_layout)
    assert list(marta_sim.TERM_NAMES) == env.term_names == ["pose", "root", "vel", "ee", "com", "goal"]
    assert list(marta_sim.INFO_TERM_KEYS) == TERM_KEYS
    assert env.preset == "EXP-01"
    assert env.control_period_s == pytest.approx(0.04)
    assert marta_sim.PRESETS == ["EXP-01", "EXP-02", "EXP-03", "EXP-04"]
    assert marta_sim.KickEnv(preset="EXP-03").control_period_s == pytest.approx(0.1)


@pytest.mark.parametrize("privileged", [True, False])
def test_gymnasium_check_env_passes(privileged):
    env = gymnasium.make("marta/Kick-v0", preset="EXP-01", privileged=privileged)
    size = marta_sim.OBS_SIZE + (marta_sim.CRITIC_SIZE if privileged else 0)
    assert env.observation_space.shape == (size,)
    assert env.observation_space.dtype == np.float32
    assert env.action_space == gymnasium.spaces.Box(-1, 1, (25,), np.float32)
    assert env.unwrapped.actor_obs_size == marta_sim.OBS_SIZE
    assert env.unwrapped.critic_obs_size == (marta_sim.CRITIC_SIZE if privileged else 0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # Determinism mismatches are warnings ("not equal although similar"): none allowed.
    assert not [w for w in caught if "equal" in str(w.message)], [str(w.message) for w in caught]
    obs, info = env.reset(seed=3)
    assert obs.dtype == np.float32 and obs.shape == (size,)
    env.close()


def test_same_seed_same_trajectory_different_seed_differs():
    a, b, c = MartaKickEnv(), MartaKickEnv(), MartaKickEnv()
    obs_a, rew_a, done_a = rollout(a, seed=11, steps=50)
    obs_b, rew_b, done_b = rollout(b, seed=11, steps=50)
    obs_c, rew_c, _ = rollout(c, seed=12, steps=50)
    assert np.array_equal(obs_a, obs_b)
    assert np.array_equal(rew_a, rew_b)
    assert done_a == done_b
    assert not np.array_equal(obs_a[0], obs_c[0])
    assert not np.array_equal(rew_a[:5], rew_c[:5])
    # Reseeding the same environment replays the episode.
    obs_a2, rew_a2, _ = rollout(a, seed=11, steps=50)
    assert np.array_equal(obs_a, obs_a2) and np.array_equal(rew_a, rew_a2)


def test_first_unseeded_reset_is_reproducible_from_np_random():
    a, b = MartaKickEnv(), MartaKickEnv()
    a.np_random, _ = gymnasium.utils.seeding.np_random(5)
    b.np_random, _ = gymnasium.utils.seeding.np_random(5)
    assert np.array_equal(a.reset()[0], b.reset()[0])
    assert np.array_equal(a.reset()[0], b.reset()[0])


def test_native_actor_and_critic_are_the_privileged_observation():
    env = MartaKickEnv(privileged=True)
    native = marta_sim.KickEnv()
    obs, _ = env.reset(seed=4)
    actor, critic, _ = native.reset(4)
    assert actor.dtype == critic.dtype == np.float32
    assert np.array_equal(obs, np.concatenate([actor, critic]))
    a, c = env.split(obs)
    assert np.array_equal(a, actor) and np.array_equal(c, critic)
    # float64 actions are the same as float32 ones of the same values.
    act = np.linspace(-0.5, 0.5, 25)
    o1, *_ = env.step(act.astype(np.float32))
    a2, c2, *_ = native.step(act)
    assert np.array_equal(o1, np.concatenate([a2, c2]))


def test_vector_env_equals_single_envs_seeded_s_plus_i():
    n, seed, steps = 3, 20, 200
    venv = MartaKickVectorEnv(n, threads=2, preset="EXP-01")
    assert venv.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP
    assert venv.single_observation_space.shape == (marta_sim.OBS_SIZE + marta_sim.CRITIC_SIZE,)
    assert venv.single_action_space.shape == (25,)
    assert venv.observation_space.shape == (n, marta_sim.OBS_SIZE + marta_sim.CRITIC_SIZE)
    singles = [MartaKickEnv(preset="EXP-01") for _ in range(n)]
    vobs, _ = venv.reset(seed=seed)
    for i, env in enumerate(singles):
        obs, _ = env.reset(seed=seed + i)
        assert np.array_equal(vobs[i], obs)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(steps):
        actions = rng.uniform(-1, 1, size=(n, 25)).astype(np.float32)
        vobs, vrew, vterm, vtrunc, infos = venv.step(actions)
        assert vobs.dtype == np.float32 and vrew.shape == (n,)
        for i, env in enumerate(singles):
            obs, rew, term, trunc, info = env.step(actions[i])
            assert vrew[i] == rew
            assert vterm[i] == term and vtrunc[i] == trunc
            for k in TERM_KEYS + ["time_s", "hit", "ball_travel_m", "min_foot_ball_m"]:
                assert infos[k][i] == info[k], k
            if term or trunc:
                ends += 1
                assert infos["_final_obs"][i]
                assert np.array_equal(infos["final_obs"][i], obs)
                assert infos["final_info"]["r_pose"][i] == info["r_pose"]
                obs, _ = env.reset()
            else:
                assert "_final_obs" not in infos or not infos["_final_obs"][i]
            assert np.array_equal(vobs[i], obs)
    # Random actions make Marta fall: the comparison went through auto-resets.
    assert ends >= n


def test_native_vector_step_and_final_rows():
    v = marta_sim.VecKickEnv(2, threads=2, rsi=False)
    assert v.num_envs == 2 and v.threads == 2
    actor, critic = v.reset(0)
    assert actor.shape == (2, marta_sim.OBS_SIZE) and critic.shape == (2, marta_sim.CRITIC_SIZE)
    for _ in range(100):
        out = v.step(-np.ones((2, 25)))
        done = out["terminated"] | out["truncated"]
        assert out["terms"].shape == (2, 6)
        assert not out["final_actor"][~done].any()
        if done.any():
            assert out["final_actor"][done].any()
            # After the auto-reset the episode clock restarted.
            assert out["critic"][done, -1].min() == pytest.approx(1.0)
            break
    else:
        pytest.fail("all -1 actions never ended an episode")
    with pytest.raises(ValueError, match="seeds for 2"):
        v.reset([1, 2, 3])


def test_reward_terms_in_info_and_in_unit_interval():
    env = MartaKickEnv()
    rng = np.random.default_rng(1)
    _, info = env.reset(seed=2)
    for k in TERM_KEYS + ["time_s", "reference_time_s", "hit", "ball_travel_m", "min_foot_ball_m",
                          "tilt_rad", "min_fall_ratio", "diverged", "guard_fault"]:
        assert k in info, k
    seen = []
    for _ in range(60):
        _, reward, term, trunc, info = env.step(rng.uniform(-1, 1, 25).astype(np.float32))
        terms = np.array([info[k] for k in TERM_KEYS])
        assert np.all((terms >= 0) & (terms <= 1)), info
        assert np.isfinite(reward) and reward >= 0
        # The reward is a positive combination of the terms: zero only if every term is.
        assert (reward > 0) == (terms.max() > 0)
        seen.append(terms)
        if term or trunc:
            env.reset()
    seen = np.array(seen)
    assert seen.max() > 0.5 and seen.min() < 0.5  # the terms vary, not constants


def test_fall_terminates_before_timeout():
    env = MartaKickEnv(timeout_s=20.0)
    env.reset(seed=0)
    for k in range(int(20.0 / env.control_period_s)):
        _, _, term, trunc, info = env.step(-np.ones(25, dtype=np.float32))
        if term or trunc:
            break
    assert term and not trunc
    assert info["time_s"] < 20.0
    # A fall: a fall link below its height, or the runtime guard's IMU tilt limit first.
    assert info["min_fall_ratio"] < 0.6 or info["guard_fault"]
    assert not info["diverged"]
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(25, dtype=np.float32))


def test_timeout_truncates():
    env = MartaKickEnv(timeout_s=0.2, rsi=False)
    obs, _ = env.reset(seed=0)
    # Hold the start pose: the first 25 observations are the joints in action units.
    hold = obs[:25].copy()
    for k in range(1, 10):
        _, _, term, trunc, info = env.step(hold)
        if term or trunc:
            break
    assert trunc and not term and k == 5
    assert info["time_s"] == pytest.approx(0.2)


def test_bad_action_shape_raises_value_error():
    env = MartaKickEnv()
    env.reset(seed=0)
    for bad in (np.zeros(24, np.float32), np.zeros((1, 25)), np.zeros(26), [0.0] * 3):
        with pytest.raises(ValueError, match="shape"):
            env.step(bad)
    with pytest.raises(ValueError):
        env.step("not an action")
    # A list of the right length is converted.
    env.step([0.0] * 25)
    venv = MartaKickVectorEnv(3, threads=2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((2, 25), np.float32))


def test_bad_files_raise_errors_naming_them(tmp_path):
    missing = tmp_path / "no_such_marta.toml"
    with pytest.raises(OSError, match="no_such_marta.toml"):
        marta_sim.KickEnv(config=str(missing))
    bad = tmp_path / "broken.toml"
    bad.write_text("this is = = not toml\n")
    with pytest.raises(ValueError, match="broken.toml"):
        MartaKickEnv(config=str(bad))
    with pytest.raises(OSError, match="no_such_ref.json"):
        marta_sim.VecKickEnv(2, reference=str(tmp_path / "no_such_ref.json"))
    ref = tmp_path / "ref.json"
    ref.write_text("{}")
    with pytest.raises(ValueError, match="ref.json"):
        marta_sim.KickEnv(reference=str(ref))
    with pytest.raises(ValueError, match="EXP-01"):
        marta_sim.KickEnv(preset="EXP-99")


def test_env_vars_name_the_default_files(tmp_path, monkeypatch):
    monkeypatch.setenv("MARTA_CONFIG", str(tmp_path / "from_env.toml"))
    with pytest.raises(OSError, match="from_env.toml"):
        marta_sim.KickEnv()
    monkeypatch.delenv("MARTA_CONFIG")
    monkeypatch.setenv("MARTA_REFERENCE", str(tmp_path / "ref_from_env.json"))
    with pytest.raises(OSError, match="ref_from_env.json"):
        marta_sim.KickEnv()


def test_noiseless_env_differs_from_noisy_in_actor_only_noise():
    noisy, clean = marta_sim.KickEnv(), marta_sim.KickEnv(noise=False)
    _, c1, _ = noisy.reset(9)
    _, c2, _ = clean.reset(9)
    # Same episode start (privileged state).
    assert np.array_equal(c1, c2)
    # The sensors deliver their latest sample (contract v2): the reset's observation is the
    # at-rest sample; from the first step on, each device's samples carry their noise. Same
    # action: the same physics (privileged state), different sensor noise (contract obs).
    act = np.zeros(noisy.action_size, dtype=np.float32)
    for _ in range(3):
        a1, c1, *_ = noisy.step(act)
        a2, c2, *_ = clean.step(act)
        assert np.array_equal(c1, c2)
        assert not np.array_equal(a1, a2)


def test_bench_rust_reports_a_rate():
    env = marta_sim.KickEnv()
    assert env.bench_rust(20, 0) > 0
    v = marta_sim.VecKickEnv(2, threads=2)
    assert v.bench_rust(10, 0) > 0


@pytest.mark.parametrize("vector", [False, True])
def test_gil_is_released_while_the_physics_runs(vector):
    import threading

    env = marta_sim.VecKickEnv(2, threads=2) if vector else marta_sim.KickEnv()
    span = {}

    def work():
        span["start"] = time.perf_counter()
        env.bench_rust(150, 0)
        span["end"] = time.perf_counter()

    ticks = []
    t = threading.Thread(target=work)
    t.start()
    while t.is_alive():
        ticks.append(time.perf_counter())
    t.join()
    start, end = span["start"], span["end"]
    assert end - start > 0.2
    # With the GIL held for the whole call this thread could not run inside it at all.
    inside = [x for x in ticks if start + 0.05 < x < end - 0.05]
    assert len(inside) > 1000


def test_randomize_draws_one_world_per_seed():
    # ``randomize=True`` reaches the Rust environment: each seed's world is drawn from the
    # [randomize] table, so the same seed replays and the nominal world differs.
    a, b = MartaKickEnv(randomize=True), MartaKickEnv(randomize=True)
    nominal = MartaKickEnv()
    obs_a, rew_a, _ = rollout(a, seed=11, steps=20)
    obs_b, rew_b, _ = rollout(b, seed=11, steps=20)
    obs_n, rew_n, _ = rollout(nominal, seed=11, steps=20)
    assert np.array_equal(obs_a, obs_b) and np.array_equal(rew_a, rew_b)
    assert not np.array_equal(rew_a, rew_n)
    v = marta_sim._native.VecKickEnv(2, threads=1, randomize=True)
    actor, _ = v.reset(11)
    assert actor.shape == (2, marta_sim.OBS_SIZE)


def test_ball_goal_reaches_the_reward_and_bad_distances_are_refused():
    # ``ball_goal_m`` reaches the Rust reward and nothing else: stepped in lockstep with the
    # same actions, the worlds stay the same; before the hit the goal term is the thesis's,
    # after it 1 + min(travel / d, 1) against the thesis's 1. A distance that is not positive
    # and finite is refused with its name.
    plain, goal = MartaKickEnv(), MartaKickEnv(ball_goal_m=0.5)
    rng = np.random.default_rng(7)
    obs_p, _ = plain.reset(seed=3)
    obs_g, _ = goal.reset(seed=3)
    hits, steps = 0, 0
    for _ in range(60):
        steps += 1
        a = rng.uniform(-1, 1, size=marta_sim.ACTION_SIZE).astype(np.float32)
        obs_p, _, term_p, trunc_p, info_p = plain.step(a)
        obs_g, _, term_g, trunc_g, info_g = goal.step(a)
        assert np.array_equal(obs_p, obs_g) and (term_p, trunc_p) == (term_g, trunc_g)
        assert info_p["hit"] == info_g["hit"] and info_p["ball_travel_m"] == info_g["ball_travel_m"]
        if info_g["hit"]:
            hits += 1
            assert info_p["r_goal"] == 1.0
            want = 1.0 + min(info_g["ball_travel_m"] / 0.5, 1.0)
            assert abs(info_g["r_goal"] - want) < 1e-9, (info_g["r_goal"], want)
        else:
            assert info_g["r_goal"] == info_p["r_goal"]
        if term_p or trunc_p:
            break
    assert 0 < hits < steps, f"{hits} of {steps} steps after the hit: both branches must run"
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="ball_goal_m"):
            marta_sim._native.VecKickEnv(1, threads=1, ball_goal_m=bad)


def test_rgb_array_render_draws_the_robot_the_ball_and_the_ghost():
    env = MartaKickEnv(render_mode="rgb_array", render_panel=160)
    assert "rgb_array" in env.metadata["render_modes"] and env.metadata["render_fps"] > 0
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (200, 320, 3) and frame.dtype == np.uint8
    ball = np.all(frame == [255, 127, 14], axis=-1)
    # The ball in both views (side: left half, top: right half), in front of the robot.
    assert ball[:, :160].sum() > 20 and ball[:, 160:].sum() > 20
    # The robot's outlines (black) in both views, below the title; the ghost (pale grey, the
    # reference's grey drawn at 60 % over white: 222) behind it.
    body = frame[40:]
    for half in (body[:, :160], body[:, 160:]):
        assert np.all(half == [0, 0, 0], axis=-1).sum() > 50
    assert (np.abs(body.astype(int) - 222).max(axis=-1) <= 2).sum() > 50
    # The picture follows the state: a step changes it.
    env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert (env.render() != frame).any()
    assert MartaKickEnv().render() is None
    with pytest.raises(ValueError, match="render_mode 'human'"):
        MartaKickEnv(render_mode="human")
