"""The learning environments: Gymnasium conformance, determinism, refusal of bad
actions, divergence, parity (Gymnasium vs functional, env vs jaxphal.simulate, fixed-step
integrator vs adaptive Kvaerno5), jit/vmap without retracing."""

from __future__ import annotations

import logging
import math

import equinox as eqx
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import jaxphal as jp
from conftest import config_path, integrator_errors
from jaxphal import envs
from jaxphal import plant as phys
from jaxphal.envs import policies

# The PD CNS in the env (1 ms control, ROS2 plant) against jaxphal.simulate (Kvaerno5,
# rtol 1e-6, continuous PD): the tip, over the whole time-compressed flexion. Measured
# 0.002 mm; the same bound as the SciPy reference test of the simulator.
PARITY_TIP_TOL_MM = 0.01
# The env's default integrator (10 ms, 2 ROS2 substeps) against Kvaerno5 at rtol 1e-9 on
# the same plant and the same held activations: tip error [mm] over a 0.5 s open-loop
# run in which the tip moves 24 mm. Measured 0.011 mm.
INTEGRATOR_TIP_TOL_MM = 0.02


@pytest.fixture(scope="module")
def track():
    return envs.PhalangeTrack()


@pytest.mark.parametrize(
    "name", ["PhalangeReach", "PhalangeTrack"]
)  # the finger's: test_finger_envs
def test_gymnasium_env_checker(name):
    env = gym.make(envs.IDS[name], render_mode="rgb_array")
    check_env(env.unwrapped)
    env.reset(seed=0)
    image = env.render()
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    assert image.std() > 0  # a drawing, not a blank canvas
    env.close()


def _episode(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        out.append(np.append(obs, r))
        if term or trunc:
            break
    return out


def test_reset_seed_is_deterministic():
    env = gym.make(envs.IDS["PhalangeReach"])
    acts = np.random.default_rng(0).uniform(0, 0.3, (20, 4))
    a, b = _episode(env, 7, acts), _episode(env, 7, acts)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    c = _episode(env, 8, acts)
    assert not np.array_equal(a[0], c[0])  # another seed, another target


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_raises(bad):
    env = gym.make(envs.IDS["PhalangeTrack"])
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0.1, bad, 0.1, 0.1]))
    venv = envs.PhalangeVectorEnv(3)  # (the size of the vector test's: one compile)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        venv.step(np.array([[0.1] * 4, [0.1, 0.1, bad, 0.1], [0.1] * 4]))


def test_out_of_range_actions_are_clipped():
    """Gymnasium actions live in [-1, 1] (activation (x + 1) / 2); beyond, they clip."""
    env = envs.PhalangeGymEnv()
    a_obs = [env.reset(seed=1)[0]] + [
        env.step(np.array([3.0, -2.0, 0.5, 7.0]))[0] for _ in range(3)
    ]
    b_obs = [env.reset(seed=1)[0]] + [
        env.step(np.array([1.0, -1.0, 0.5, 1.0]))[0] for _ in range(3)
    ]
    assert all(np.array_equal(x, y) for x, y in zip(a_obs, b_obs, strict=True))
    assert np.array_equal(a_obs[-1][42:46], [1.0, 0.0, 0.75, 1.0])  # the applied activation


def test_spaces_are_normalised_float32():
    """What RL libraries expect (SB3's checker warns on anything else): actions in
    [-1, 1], float32 actions and observations."""
    env = gym.make(envs.IDS["PhalangeTrack"])
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
    assert env.observation_space.dtype == np.float32
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    obs, *_ = env.step(env.action_space.sample())
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)


# FingerTrack's (~30 s of compiling) in the slow suite.
@pytest.mark.parametrize(
    "task", ["PhalangeTrack", pytest.param("FingerTrack", marks=pytest.mark.slow)]
)
def test_gymnasium_matches_functional(task):
    """Same seed and actions: the adapter's trajectory is the functional env's, bitwise."""
    track = envs.ENVS[task]()
    params = track.default_params
    acts = np.random.default_rng(1).uniform(-1.0, -0.5, (30, track.num_actions))  # a 0-0.25
    env = envs.PhalangeGymEnv(task, params=params)
    gym_obs, _ = env.reset(seed=11)
    gym_rows = [(gym_obs, ())]
    for a in acts:
        o, r, term, trunc, _ = env.step(a)
        gym_rows.append((o, (r, term, trunc)))

    key, k = jax.random.split(envs.reset_key(np.random.default_rng(11)))
    obs, state = jax.jit(track.reset)(k, params)
    rows = [(np.asarray(obs, np.float32), ())]
    step = jax.jit(track.step_env)
    for a in acts:
        key, k = jax.random.split(key)
        obs, state, r, term, trunc, _ = step(k, state, jnp.asarray(envs.activation(a)), params)
        rows.append((np.asarray(obs, np.float32), (float(r), bool(term), bool(trunc))))
    for (o1, x1), (o2, x2) in zip(gym_rows, rows, strict=True):
        assert np.array_equal(o1, o2) and x1 == x2


def test_vector_env_matches_functional_and_autoresets(track):
    n = 3
    venv = gym.make_vec(
        envs.IDS["PhalangeTrack"], num_envs=n, vectorization_mode="vector_entry_point"
    )
    params = track.default_params
    obs, _ = venv.reset(seed=5)
    assert (
        obs.shape == (n, envs.OBS_SIZE)
        and venv.unwrapped.metadata["autoreset_mode"].value == "SameStep"
    )
    key, k = jax.random.split(envs.reset_key(np.random.default_rng(5)))
    f_obs, state = jax.jit(jax.vmap(track.reset, (0, None)))(jax.random.split(k, n), params)
    assert np.array_equal(obs, np.asarray(f_obs, np.float32))
    # Short horizon via params: every env truncates at step 5 and resets in the same step.
    short = eqx.tree_at(lambda p: p.horizon, params, jnp.asarray(0.05))
    venv = envs.PhalangeVectorEnv(n, params=short)
    venv.reset(seed=5)
    for _ in range(5):
        obs, rew, term, trunc, info = venv.step(np.full((n, 4), -0.8))  # a = 0.1
    assert trunc.all() and not term.any()
    assert info["_final_obs"].all()
    assert np.allclose(info["final_obs"][:, -1], 1.0)  # phase t / horizon of the last obs
    assert np.allclose(obs[:, -1], 0.0)  # ... and the new episode's first


# (dt, horizon) pairs whose episodes are stepped to the end: round(horizon / dt) steps,
# including ratios that are not integers (0.05 / 7e-3 = 7.14: 7 steps, not 8) and ones
# where a sum of dt overshoots (1.0 / 3e-3: 333 steps; summing dt gave 334).
EPISODE_LENGTHS = [(dt, h) for dt in (1e-3, 3e-3, 7e-3, 0.01) for h in (0.05, 0.3, 1.0)]


def _hold_run(track, params, n):
    """`n` step_env calls holding the pre-tension (no auto-reset): per-step truncated,
    terminated, steps and t, jitted."""
    a = jnp.full(4, params.physics.controller.pretension / params.f_max)

    def run(params):
        _, s = track.reset(jax.random.PRNGKey(0), params)

        def body(s, _):
            _, s, _, te, tr, info = track.step_env(None, s, a, params)
            return s, (tr, te, s.steps, info["t"])

        return jax.lax.scan(body, s, None, length=n)[1]

    return run


def test_episode_length_is_horizon_over_dt(track):
    """Truncation counts steps: an episode ends after exactly round(horizon / dt) control
    intervals at any dt (not one more from rounding in a sum of dt), t = steps * dt, and
    policies.rollout's default length is the same."""
    base = track.default_params
    n_max = max(round(h / dt) for dt, h in EPISODE_LENGTHS) + 3
    batch = jax.tree_util.tree_map(
        lambda *x: jnp.stack(x),
        *[
            eqx.tree_at(lambda p: (p.dt, p.horizon), base, (jnp.asarray(dt), jnp.asarray(h)))
            for dt, h in EPISODE_LENGTHS
        ],
    )
    tr, te, steps, t = map(np.asarray, jax.jit(jax.vmap(_hold_run(track, base, n_max)))(batch))
    assert not te.any()
    for i, (dt, h) in enumerate(EPISODE_LENGTHS):
        n = round(h / dt)
        assert int(np.argmax(tr[i])) + 1 == n, (dt, h, n)  # first truncation: step n
        assert not tr[i, : n - 1].any()
        np.testing.assert_array_equal(steps[i], np.arange(1, n_max + 1))
        np.testing.assert_array_equal(t[i], np.arange(1, n_max + 1) * dt)
    # policies.rollout steps one horizon by default, round(horizon / dt): the same count.
    # (Both run 333 steps, one compiled program: 2.2975 / 7e-3 = 328.2, 5 steps past.)
    for (dt, h), extra in [((3e-3, 1.0), 0), ((7e-3, 2.2975), 5)]:
        params = eqx.tree_at(lambda p: (p.dt, p.horizon), base, (jnp.asarray(dt), jnp.asarray(h)))
        n = round(h / dt)
        res = policies.rollout(
            track, policies.pretension(), params, jax.random.PRNGKey(1), 2, n + extra or None
        )
        assert res["length"].tolist() == [n] * 2, (dt, h)  # (extra: masked after the end)
        assert not res["terminated"].any()


@pytest.mark.slow  # CI time (~25 s: 60,000 steps); the count at 1 ms stays in CI (above)
def test_paper_episode_length_at_1ms(track):
    """The paper's 60 s episode at a 1 ms control interval ends after 60000 steps
    (summing dt it took 60001), stepped to the end."""
    params = track.paper_params("flexion", dt=1e-3)
    tr, te, steps, t = map(np.asarray, jax.jit(_hold_run(track, params, 60_001))(params))
    assert not te.any()
    assert int(np.argmax(tr)) + 1 == 60_000 and not tr[:59_999].any()
    assert float(t[59_999]) == 60.0


# The finger tasks' resets compile for about 10 s each: in the slow suite.
@pytest.mark.parametrize(
    "task",
    [t if t.startswith("Phalange") else pytest.param(t, marks=pytest.mark.slow) for t in envs.ENVS],
)
def test_spaces_follow_the_physics(task):
    """num_actions and obs_size are the physics' MTU count and what observe returns; a
    physics with another MTU count than the env's config is refused."""
    env = envs.ENVS[task]()
    params = env.default_params
    assert env.num_actions == params.physics.n_mtu
    obs, s = env.reset(jax.random.PRNGKey(0), params)
    assert obs.shape == (env.obs_size,) and s.last_action.shape == (env.num_actions,)
    assert envs.OBS_SIZE == envs.PhalangeTrack().obs_size == 31 + 4 * 4
    physics = envs.PhalangeTrack().default_params.physics
    three = eqx.tree_at(
        lambda p: (p.mtu.insertions, p.mtu.origins),
        physics,
        (physics.mtu.insertions[:3], physics.mtu.origins[:3]),
    )
    with pytest.raises(ValueError, match="3 MTUs"):
        envs.PhalangeTrack().make_params(three)


@pytest.mark.parametrize(
    "task",
    [t if t.startswith("Phalange") else pytest.param(t, marks=pytest.mark.slow) for t in envs.ENVS],
)
def test_info_like_has_the_structure_of_a_steps_info(task):
    """What the Gymnasium adapters size their packed info by (`info_like`, no step
    traced) has the keys, shapes and dtypes of `step_env`'s info."""
    env = envs.ENVS[task]()
    params = env.default_params
    key = jax.random.PRNGKey(0)
    state = jax.eval_shape(env.reset, key, params)[1]
    action = jax.ShapeDtypeStruct((env.num_actions,), jnp.float64)
    info = jax.eval_shape(env.step_env, key, state, action, params)[5]
    like = jax.eval_shape(env.info_like, state, params)
    assert {k: (v.shape, v.dtype) for k, v in like.items()} == {
        k: (v.shape, v.dtype) for k, v in info.items()
    }


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"dt": 0.0}, "make_params: dt: must be > 0, got 0.0"),
        ({"dt": float("nan")}, "make_params: dt: must be finite, got nan"),
        ({"horizon": 0.005}, "make_params: horizon: must be >= dt = 0.01, got 0.005"),
        ({"f_max": -0.05}, "make_params: f_max: must be > 0, got -0.05"),
        ({"w_effort": -1.0}, "make_params: w_effort: must be >= 0, got -1.0"),
        ({"error_cap": 0.0}, "make_params: error_cap: must be > 0"),
        ({"length_range": (1.2, 1.6)}, "make_params: length_range: must be (lo, hi) with"),
        ({"obs_noise": -0.1}, "make_params: obs_noise: must be >= 0, got -0.1"),
        ({"delay": 1.5}, "make_params: delay: must be a whole number of control steps"),
        ({"strength": (1, 0, 1, 1)}, "make_params: strength: must be > 0"),
        ({"strength": (1.0, 0.5)}, "make_params: strength: must be one factor or one per MTU (4)"),
        ({"length_range": (0.5, 1.0, 1.6)}, "make_params: length_range: must be (lo, hi) with"),
        ({"randomise": {"mass": (1.2, 0.8)}}, "make_params: randomise.mass: must be (lo, hi)"),
        ({"randomise": {"masses": 1}}, "make_params: randomise: must be a dict of mass, kse,"),
        ({"randomise": {"attachment": -1e-3}}, "make_params: randomise.attachment: must be >="),
        ({"joint_range": (0.5, -0.5)}, "make_params: joint_range: must be (lo, hi) [rad], lo <"),
        ({"joint_range": (float("nan"), 1.0)}, "make_params: joint_range: must be (lo, hi)"),
        (
            {"joint_range": np.ones((2, 5, 3)) * [[[-1]], [[1]]]},
            "make_params: joint_range: "
            "must be (lo, hi), each a scalar, (3,) or (1, 3), got shape (2, 5, 3)",
        ),
    ],
)
def test_make_params_refuses_bad_values_in_one_line(overrides, message):
    with pytest.raises(ValueError) as e:
        envs.PhalangeTrack().make_params(**overrides)
    assert str(e.value).startswith(message) and "\n" not in str(e.value), str(e.value)


def _ranges(env, **fields):
    r = env.default_ranges()
    new = [jnp.asarray(v, jnp.float64) for v in fields.values()]
    return eqx.tree_at(lambda r: [getattr(r, k) for k in fields], r, new)


@pytest.mark.parametrize(
    "task, ranges, message",
    [
        ("PhalangeTrack", {"kind_probs": (0, 0, 0)}, "kind_probs: must be >= 0 with a positive"),
        ("PhalangeTrack", {"rise": (0.0, 1.0)}, "rise: must be (lo, hi) with lo > 0 [s]"),
        ("PhalangeTrack", {"dwell": (-1.0, 1.0)}, "dwell: must be (lo, hi) with lo >= 0"),
        ("PhalangeTrack", {"amplitude": (0.5, 0.2)}, "amplitude: must be (lo, hi) with lo <="),
        ("PhalangeTrack", {"rpm": (12.0, np.nan)}, "rpm: must be finite, got [12.0, nan]"),
        ("PhalangeReach", {"rise": (0.0, 0.0)}, "rise: must be (lo, hi) with lo > 0 [s]"),
        ("FingerPose", {"low": np.ones((3, 3))}, "low: must be <= ranges.high entry by entry"),
    ],
)
def test_make_params_refuses_bad_task_ranges_in_one_line(task, ranges, message):
    """A task's ranges: the draws would otherwise come out NaN (kind_probs summing to 0,
    a zero rise) or outside what was asked, without an error."""
    env = envs.ENVS[task]()
    with pytest.raises(ValueError) as e:
        env.make_params(ranges=_ranges(env, **ranges))
    assert str(e.value).startswith(f"make_params: ranges.{message}") and "\n" not in str(e.value)


def test_gymnasium_adapters_refuse_params_they_would_misuse():
    """Options beside `params=` would be dropped, and a delay above the env's max_delay
    clamped by the traced lookup: both refused before anything compiles."""
    p = envs.PhalangeTrack().make_params(delay=8)
    with pytest.raises(TypeError, match="^dt: give it to env.make_params, not beside params=$"):
        envs.PhalangeGymEnv(params=p, dt=0.005)
    message = r"^params: delay = 8 control steps > the env's max_delay = 2$"
    with pytest.raises(ValueError, match=message):
        envs.PhalangeGymEnv(params=p, max_delay=2)
    with pytest.raises(ValueError, match=message):
        envs.PhalangeVectorEnv(2, params=p, max_delay=2)


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"n_sub": 0}, "n_sub: must be an integer >= 1, got 0"),
        ({"n_sub": 2.5}, "n_sub: must be an integer >= 1, got 2.5"),
        ({"n_jac": True}, "n_jac: must be an integer >= 1, got True"),
        ({"n_sub": 4, "n_jac": 3}, "n_jac: must divide n_sub = 4, got 3"),
        ({"max_delay": -1}, "max_delay: must be an integer >= 0, got -1"),
    ],
)
def test_static_settings_are_refused_in_one_line(settings, message):
    """The functional env's static settings, given to it or through `gymnasium.make`
    (which refuses them before anything compiles)."""
    with pytest.raises(ValueError, match=f"^{message}$"):
        envs.PhalangeTrack(**settings)
    with pytest.raises(ValueError, match=f"^{message}$"):
        gym.make("jaxphal/PhalangeTrack-v0", **settings)


def test_gymnasium_keywords_split_into_static_settings_and_params():
    """`gymnasium.make(id, n_jac=2, max_delay=3, horizon=2.0)`: the static settings go
    to the functional env (its own compiled step), the horizon to its params. (The
    default n_sub keeps the settled start from the session's cache.)"""
    from jaxphal.envs import _gym

    overrides = {"n_jac": 2, "max_delay": 3, "horizon": 2.0}
    env, params = _gym._make("PhalangeTrack", None, overrides)
    assert (env.n_sub, env.n_jac, env.max_delay) == (2, 2, 3)
    assert float(params.horizon) == 2.0


def test_functional_env_jit_vmap_one_trace(track):
    """Params (physics, dt, weights) are traced: a vmapped batch with per-env values
    and new values afterwards reuse one compilation; a batch runs in one lax.scan."""
    traces = []
    base = track.default_params

    @jax.jit
    def run(keys, f_max, dt):
        traces.append(1)

        def one(key, f_max, dt):
            params = eqx.tree_at(lambda p: (p.f_max, p.dt), base, (f_max, dt))
            obs, s = track.reset(key, params)

            def body(s, k):
                obs, s, r, te, tr, _ = track.step(k, s, jnp.full(4, 0.1), params)
                return s, r

            return jax.lax.scan(body, s, jax.random.split(key, 10))[1]

        return jax.vmap(one)(keys, f_max, dt)

    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    r1 = run(keys, jnp.array([0.05, 0.05, 0.1, 0.1]), jnp.array([0.01, 0.005, 0.01, 0.005]))
    r2 = run(keys, jnp.array([0.06, 0.05, 0.1, 0.2]), jnp.array([0.01, 0.01, 0.01, 0.01]))
    assert len(traces) == 1
    assert (
        r1.shape == (4, 10)
        and np.isfinite(np.asarray(r1)).all()
        and np.isfinite(np.asarray(r2)).all()
    )
    # the per-env values matter: the same key with other f_max/dt gives other rewards
    assert not np.allclose(np.asarray(r1[1]), np.asarray(r2[1]))  # dt 0.005 vs 0.01
    assert not np.allclose(np.asarray(r1[3]), np.asarray(r2[3]))  # f_max 0.1 vs 0.2


def test_worst_continuation_costs_the_termination_rate(track):
    """A continuing step costs at most the termination rate times dt, and exactly that
    with the tip error above the cap and every activation at 1 (a constructed case:
    a cap of 0 mm, so the rate is the effort at a = 1 alone)."""
    params = eqx.tree_at(lambda p: p.error_cap, track.default_params, jnp.asarray(0.0))
    _, s = track.reset(jax.random.PRNGKey(0), params)
    step = jax.jit(track.step_env)
    rate_dt = float(track.termination_rate(params) * params.dt)
    for a in (0.0, 0.5, 1.0):
        _, _, r, term, _, info = step(None, s, jnp.full(4, a), params)
        assert not bool(term) and float(info["tip_error_mm"]) > 0.0
        assert float(r) >= -rate_dt * (1 + 1e-12)
    np.testing.assert_allclose(float(r), -rate_dt, rtol=1e-12)


def test_divergence_terminates_with_reason(track):
    params = track.default_params
    obs, s = track.reset(jax.random.PRNGKey(0), params)
    # A non-finite action makes a non-finite plant: terminated, reason reported, and the
    # returned observation and state stay finite (the last finite plant is kept).
    obs2, s2, r, term, trunc, info = jax.jit(track.step_env)(
        None, s, jnp.array([jnp.nan, 0.1, 0.1, 0.1]), params
    )
    assert bool(term) and not bool(trunc)
    assert envs.REASONS[int(info["termination_reason"])] == "non_finite"
    assert np.isfinite(np.asarray(obs2)).all() and np.isfinite(float(r))
    # Termination is charged the worst continuation: the termination rate for this step
    # and every step of the horizon left.
    rate = float(track.termination_rate(params))
    assert rate == float(params.error_cap) + 4 * float(params.w_effort)
    n = int(track.num_steps(params))
    np.testing.assert_allclose(float(r), -rate * float(params.dt) * n, rtol=1e-12)
    # A tendon whose free end has flown off (slack beyond max_slack).
    divergence = jax.jit(track.divergence)
    flown = eqx.tree_at(lambda x: x.plant.mtu.q_se, s, s.plant.mtu.q_se.at[2].set(-0.02))
    assert envs.REASONS[int(divergence(flown, params))] == "tendon_slack"
    # An SE force far beyond F_max.
    hard = eqx.tree_at(lambda x: x.plant.mtu.q_se, s, s.plant.mtu.q_se.at[0].set(1e-4))  # 16 N
    assert envs.REASONS[int(divergence(hard, params))] == "tendon_force"
    # A phalange flopped over (tendon lengths far from the start lengths).
    flip = eqx.tree_at(lambda x: x.plant.real.rot, s, jnp.diag(jnp.array([1.0, -1.0, -1.0]))[None])
    assert envs.REASONS[int(divergence(flip, params))] == "tendon_length"
    # A joint turned past its range (none by default on the phalange: the finger's).
    bent = eqx.tree_at(lambda x: x.plant.real.theta, s, s.plant.real.theta.at[0, 2].set(0.3))
    assert int(divergence(bent, params)) == 0
    limited = track.make_params(joint_range=([-np.inf, -np.inf, -0.2], [np.inf, np.inf, 0.2]))
    assert envs.REASONS[int(divergence(bent, limited))] == "joint_range"
    # The start state itself is sane.
    assert int(divergence(s, params)) == 0
    assert int(divergence(s, limited)) == 0


def test_start_state_is_settled(track):
    """Episodes start at the pre-tension equilibrium: holding F_PT, nothing moves.
    (With the joint free about X0 and Z0 the upright equilibrium is a saddle, so round-
    off grows slowly; from the unsettled rest state the tip would move by 1.1e-7 m.)"""
    params = track.default_params
    obs, s = track.reset(jax.random.PRNGKey(0), params)
    f_pt = float(params.physics.controller.pretension)
    assert np.allclose(np.asarray(phys.readout(s.plant, params.physics).f_se), f_pt, rtol=1e-3)
    a = jnp.full(4, f_pt / float(params.f_max))

    @jax.jit
    def hold(s):
        return jax.lax.fori_loop(0, 20, lambda i, s: track.step_env(None, s, a, params)[1], s)

    s2 = hold(s)
    tip0 = np.asarray(phys.readout(s.plant, params.physics).tip)
    tip1 = np.asarray(phys.readout(s2.plant, params.physics).tip)
    assert np.abs(tip1 - tip0).max() < 1e-8  # [m] over 0.2 s


def test_pd_cns_matches_simulate():
    """With the paper's PD CNS as the policy (flexion gains, 1 ms control), the env's
    real tip follows jaxphal.simulate's on the same time-compressed flexion (30 deg
    out in 0.7 s and back)."""
    settle_s, t0, rise, dwell, fall = 10.0, 0.3, 0.7, 0.3, 0.7
    horizon = t0 + rise + dwell + fall + 0.2
    cfg = jp.load_config(
        config_path("flexion"),
        [
            f"trajectory.t_start={settle_s + t0}",
            f"trajectory.rise={rise}",
            f"trajectory.dwell={dwell}",
            f"trajectory.fall={fall}",
            f"sim.t_end={settle_s + horizon}",
            "sim.save_dt=0.01",
            "sim.energy=false",
        ],
    )
    ref = jp.simulate(cfg)
    env = envs.PhalangeTrack()
    params = env.params_for("flexion", cfg.params, dt=0.001, horizon=horizon)
    f = lambda *x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
    params = eqx.tree_at(
        lambda p: (
            p.ranges.amplitude,
            p.ranges.t_start,
            p.ranges.rise,
            p.ranges.dwell,
            p.ranges.fall,
        ),
        params,
        (f(math.pi / 6, math.pi / 6), f(t0, t0), f(rise, rise), f(dwell, dwell), f(fall, fall)),
    )
    res = policies.rollout(env, policies.pd_cns(), params, jax.random.PRNGKey(0), 1)
    assert not bool(res["terminated"][0])
    tip = np.asarray(res["tip"])[9::10]  # env step k ends at t = (k + 1) ms: the 10 ms grid
    ref_tip = np.asarray(ref.real_tip)[int(settle_s / 0.01) + 1 :][: len(tip)]
    err_mm = np.abs(tip - ref_tip).max() * 1e3
    assert err_mm < PARITY_TIP_TOL_MM, f"env vs simulate: {err_mm:.3g} mm"
    # ... and both follow the desired path (the motion is 20 mm at the tip).
    want = np.asarray(res["desired"])[9::10]
    assert np.abs(tip - want).max() * 1e3 < 0.01


def test_integrator_matches_adaptive_solve(track):
    """The env's fixed-step ROS2 (10 ms, 2 substeps) against diffrax Kvaerno5 at tight
    tolerances on the same plant with the same activations held per interval, and its
    second order: 4 substeps cut the error by more than 3x. (Open loop the free joint
    amplifies every difference, so the run is 0.5 s; the tip moves ~24 mm.)"""
    params = track.default_params
    t = np.arange(50) * 0.01
    acts = 0.1 + 0.02 * np.stack(
        [
            np.sin(2 * np.pi * t / p + q)
            for p, q in ((1.3, 0.0), (1.7, 1.0), (0.9, 2.0), (1.1, 3.0))
        ],
        axis=1,
    )
    n, j = track.n_sub, track.n_jac
    err, moved = integrator_errors(params, acts, ((n, j), (2 * n, j)))
    assert moved > 10.0  # a real motion (mm), not a hold
    coarse, fine = err
    assert coarse < INTEGRATOR_TIP_TOL_MM, f"ROS2 vs Kvaerno5: {err} mm over {moved:.3g} mm"
    assert fine < coarse / 3


@pytest.mark.slow  # CI time: two more envs compile (~40 s)
def test_random_actions_converge_at_the_substeps_the_docs_advise():
    """Under actions drawn uniformly every 10 ms the default 2 substeps are coarse
    (docs/rl.md, Under random actions); `n_sub=8` gives the episodes of 32 substeps:
    the same lengths but at most one, and returns within 1 (measured: 15 of 16, 0.29)."""
    lengths, returns = [], []
    for n in (8, 32):
        env = envs.PhalangeTrack(n_sub=n)
        r = policies.rollout(
            env, policies.random_uniform(), env.default_params, jax.random.PRNGKey(1), 16
        )
        lengths.append(np.asarray(r["length"]))
        returns.append(np.asarray(r["return"]))
    assert np.sum(lengths[0] != lengths[1]) <= 1, lengths
    assert np.abs(returns[0] - returns[1]).max() < 1.0


def test_rollout_compiles_once_per_kind_of_policy(track, caplog):
    """A policy's arrays are traced: a rollout with other gains runs the compiled program
    (`jaxphal evaluate` scores every checkpoint with one compile)."""
    params = track.default_params
    run = lambda kp: policies.rollout(  # noqa: E731
        track, policies.pd_cns(kp=kp), params, jax.random.PRNGKey(0), 2, 3
    )
    first = run(1000.0)
    with jax.log_compiles(), caplog.at_level(logging.WARNING):
        second = run(3000.0)
    assert not [r.getMessage() for r in caplog.records if "jit(_rollout)" in r.getMessage()]
    assert not np.array_equal(first["return"], second["return"])  # the new gain acted


@pytest.mark.slow
def test_baselines_rank():
    """PD CNS (the paper's gains for this joint, at the default 10 ms) tracks; zero and
    random policies are far worse."""
    env = envs.PhalangeTrack()
    params = env.default_params
    key = jax.random.PRNGKey(3)
    ret = {
        name: float(
            np.mean(policies.rollout(env, policies.BASELINES[name](), params, key, 4)["return"])
        )
        for name in ("pd_cns", "zero", "random")
    }
    assert ret["pd_cns"] > -5.0  # mean tip error well under 1 mm
    assert ret["zero"] < 20 * ret["pd_cns"] and ret["random"] < 20 * ret["pd_cns"]


def test_obs_layout_names_the_blocks(track):
    """The layout the PD CNS reads its tendon lengths from matches `observe`."""
    from jaxphal.envs import _env

    params = track.default_params
    _, s = track.reset(jax.random.PRNGKey(0), params)
    a = jnp.array([0.1, 0.2, 0.3, 0.4])
    obs, s, *_ = jax.jit(track.step_env)(None, s, a, params)
    at = _env.obs_layout(4)
    assert at["phase"].stop == track.obs_size == obs.shape[0]
    np.testing.assert_array_equal(obs[at["last_action"]], a)
    np.testing.assert_allclose(float(obs[at["phase"]][0]), float(s.t / params.horizon))
    r = phys.readout(s.plant, params.physics)
    np.testing.assert_allclose(obs[at["length"]], (r.length - s.rest_length) / _env._LEN)
    np.testing.assert_allclose(obs[at["force"]], r.f_se / params.f_max)


# The interop checks on the phalange in CI and on the finger (the same adapter code over
# its 81-state plant, ~30 s of compiling each) in the slow suite.
INTEROP = ["PhalangeTrack", pytest.param("FingerTrack", marks=pytest.mark.slow)]


@pytest.mark.parametrize("task", INTEROP)
def test_gymnasium_env_pickles(task):
    """`pickle.dumps(env)` of a made env (wrappers included): the copy carries the
    episode on exactly (its compiled programs are rebuilt from the cache)."""
    import pickle

    env = gym.make(envs.IDS[task])
    env.reset(seed=3)
    a = np.full(env.action_space.shape, 0.2)
    env.step(a)
    copy = pickle.loads(pickle.dumps(env))
    for _ in range(3):
        o1, r1, *_ = env.step(a)
        o2, r2, *_ = copy.step(a)
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2


@pytest.mark.parametrize("task", INTEROP)
def test_gymnasium_wrappers_step_the_env(task):
    """Gymnasium's common wrappers over a made env: RescaleAction maps [0, 1] onto the
    env's [-1, 1] and actions outside it end clipped (ClipAction in front; the env and
    RescaleAction clip too), so the bare env given the mapped actions earns the same
    rewards; TimeLimit truncates, RecordEpisodeStatistics sums the bare rewards of the
    episode, NormalizeReward and NormalizeObservation return finite values from their
    running statistics, FlattenObservation keeps the flat observation. (Random activations
    throw the finger out of its joint range within a few steps: the wrapped env then ends
    its episode where the bare env does.)"""
    from gymnasium import wrappers as w

    n = 12
    env = gym.make(envs.IDS[task])
    zero, one = (np.full(env.action_space.shape, x, np.float32) for x in (0.0, 1.0))
    rescaled = w.RescaleAction(env, zero, one)
    env = w.TimeLimit(w.ClipAction(rescaled), n)  # ClipAction takes any action
    env = w.FlattenObservation(
        w.NormalizeObservation(w.NormalizeReward(w.RecordEpisodeStatistics(env)))
    )
    raw = gym.make(envs.IDS[task])
    assert rescaled.action_space == gym.spaces.Box(0.0, 1.0, zero.shape, np.float32)
    acts = np.random.default_rng(2).uniform(-0.5, 1.5, (n, *env.action_space.shape))
    obs, _ = env.reset(seed=5)
    raw.reset(seed=5)
    raw_rewards, rewards = [], []
    for i, a in enumerate(acts):
        obs, r, term, trunc, info = env.step(a.astype(np.float32))
        _, raw_r, raw_term, *_ = raw.step(-1.0 + 2.0 * np.clip(a, 0.0, 1.0))
        raw_rewards.append(raw_r)
        rewards.append(r)
        assert obs.shape == raw.observation_space.shape and np.isfinite(obs).all()
        assert term == raw_term and trunc == (i == n - 1)
        if term:
            break
    steps = len(rewards)
    assert steps == n if task == "PhalangeTrack" else steps > 1
    assert info["episode"]["l"] == steps
    assert info["episode"]["r"] == pytest.approx(sum(raw_rewards), rel=1e-6)
    assert np.isfinite(rewards).all() and not np.allclose(rewards, raw_rewards)
    assert env.get_wrapper_attr("obs_rms").count > steps


def test_env_instances_share_their_compiled_programs():
    """A second env of the same task (its EnvParams options included: they are traced)
    runs the first one's compiled programs, as does a vector env of the same size; another
    task has its own. (Only programs that other tests of this file compile too.)"""
    a, b = (gym.make(envs.IDS["PhalangeTrack"]).unwrapped for _ in range(2))
    c = gym.make(envs.IDS["PhalangeTrack"], w_effort=0.5, obs_noise=0.01).unwrapped
    assert a._step is b._step is c._step and a._reset is b._reset is c._reset
    reach = gym.make(envs.IDS["PhalangeReach"]).unwrapped
    assert reach._step is not a._step
    v, w = envs.PhalangeVectorEnv(3), envs.PhalangeVectorEnv(3)
    assert v._step is w._step and v._step is not a._step


def test_a_step_moves_one_array_each_way(monkeypatch):
    """Lean dispatch: a Gymnasium step, of one env and of a vector env, runs under
    `jax.transfer_guard("disallow")` (no implicit transfer but the action's upload, allowed
    for the step's call alone: no value fetched on its own) and downloads its results in
    one transfer, allowed for it alone (`_download`)."""
    from jaxphal.envs import _gym

    env = gym.make(envs.IDS["PhalangeTrack"])
    env.reset(seed=0)
    venv = envs.PhalangeVectorEnv(3)
    venv.reset(seed=0)
    gets = []
    download = _gym._download
    monkeypatch.setattr(_gym, "_download", lambda x: gets.append(x) or download(x))
    with jax.transfer_guard("disallow"):
        for _ in range(3):
            obs, reward, *_ = env.step(env.action_space.sample())
            assert np.isfinite(obs).all() and np.isfinite(reward)
            obs, reward, *_ = venv.step(venv.action_space.sample())
            assert np.isfinite(obs).all() and np.isfinite(reward).all()
    assert len(gets) == 6 and all(isinstance(x, jax.Array) for x in gets)


def test_setting_params_takes_effect_and_is_checked():
    """`env.params = p` on a Gymnasium env steps as an env made with p (the compiled step
    is reused), and params of another shape are refused with a one-line ValueError."""
    env = gym.make(envs.IDS["PhalangeTrack"]).unwrapped
    p = env.env.make_params(w_effort=0.5)
    made = envs.PhalangeGymEnv(params=p)
    a = np.zeros(4, np.float32)  # activations 0.5: an effort of 1
    env.reset(seed=0)
    default = env.step(a)[1]
    env.params = p
    for e in (env, made):
        e.reset(seed=0)
    changed, expected = env.step(a)[1], made.step(a)[1]
    assert changed == expected and changed != default
    with pytest.raises(ValueError, match="^params: expected an EnvParams with the tree"):
        env.params = envs.FingerTrack().default_params
    assert env.params is p


@pytest.mark.parametrize("task", INTEROP)
def test_record_video_writes_an_episode(task, tmp_path):
    """Gymnasium's RecordVideo (moviepy, a dev dependency) records a whole episode of
    rgb_array frames (600 steps on the phalange; the finger's ends when it leaves its
    range) into one MP4 at the env's render_fps."""
    from gymnasium.wrappers import RecordVideo
    from moviepy import VideoFileClip

    env = gym.make(envs.IDS[task], render_mode="rgb_array")
    folder = tmp_path / "videos"
    env = RecordVideo(env, str(folder), episode_trigger=lambda e: e == 0, disable_logger=True)
    env.reset(seed=0)
    a = np.full(env.action_space.shape, 0.1, np.float32)
    steps, done = 0, False
    while not done:
        *_, terminated, truncated, _ = env.step(a)
        steps, done = steps + 1, terminated or truncated
    env.close()
    (video,) = folder.glob("*.mp4")
    with VideoFileClip(str(video)) as clip:
        fps = env.metadata["render_fps"]
        assert clip.size == [640, 320] and clip.duration == pytest.approx(
            (steps + 1) / fps, abs=0.1
        )


ASYNC = """
import sys
import gymnasium as gym, numpy as np
import jaxphal

if __name__ == "__main__":
    env_id = sys.argv[2]
    gym.make(env_id).reset(seed=0)  # JAX running before the fork
    kw = {"context": sys.argv[1]} if sys.argv[1] != "fork" else {}
    v = gym.make_vec(env_id, num_envs=2, vectorization_mode="async", vector_kwargs=kw)
    obs, _ = v.reset(seed=0)
    s = gym.make_vec(env_id, num_envs=2, vectorization_mode="sync")
    ref, _ = s.reset(seed=0)
    assert np.array_equal(obs, ref)
    print("async ok")
    v.close()
"""


@pytest.mark.parametrize(
    ("context", "task"),
    [
        ("spawn", "PhalangeTrack"),
        ("fork", "PhalangeTrack"),
        pytest.param("spawn", "FingerTrack", marks=pytest.mark.slow),
    ],
)
def test_async_vector_mode_spawns_or_refuses_fork(context, task, tmp_path):
    """Gymnasium's async vector mode works with a spawn context (and matches the sync
    mode); with the default fork context the workers refuse in one clear line instead of
    deadlocking in JAX."""
    import subprocess
    import sys

    script = tmp_path / "async_probe.py"
    script.write_text(ASYNC)
    r = subprocess.run(
        [sys.executable, str(script), context, envs.IDS[task]],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if context == "spawn":
        assert r.returncode == 0 and "async ok" in r.stdout, r.stderr[-2000:]
    else:
        assert r.returncode != 0
        assert "cannot run in a process forked after JAX started" in r.stderr
        assert "vector_kwargs={'context': 'spawn'}" in r.stderr


@pytest.mark.parametrize("task", INTEROP)
def test_gymnax_adapter_runs_in_gymnax_wrappers(task):
    """`envs.as_gymnax`: gymnax's LogWrapper and FlattenObservationWrapper in a jitted
    `lax.scan` (a float32 carry, with float64 on for the process), GymnaxToGymWrapper and
    GymnaxToVectorGymWrapper. On the phalange one 6 s episode ends by truncation after
    600 steps; the finger, which leaves its range holding this action, ends its episodes
    where the env's flags say."""
    pytest.importorskip(
        "gymnax", reason="gymnax is optional (gymnax 1.1 pins gymnasium < 1.4; not in CI)"
    )
    from gymnax.wrappers.gym import GymnaxToGymWrapper, GymnaxToVectorGymWrapper
    from gymnax.wrappers.purerl import FlattenObservationWrapper, LogWrapper

    inner = envs.ENVS[task]()
    env = envs.as_gymnax(inner)
    params = env.default_params
    assert env.observation_space(params).shape == (inner.obs_size,)
    a = jnp.full(inner.num_actions, 0.1, jnp.float32)
    w = LogWrapper(FlattenObservationWrapper(env))
    carry = w.reset(jax.random.PRNGKey(0), params)

    def body(c, k):
        obs, state, r, term, trunc, info = w.step(k, c[1], a, params)
        return (obs, state), (r, term | trunc, trunc, info["returned_episode"])

    keys = jax.random.split(jax.random.PRNGKey(1), 700)
    (obs, _), (r, done, trunc, ended) = jax.jit(lambda c: jax.lax.scan(body, c, keys))(carry)
    assert obs.dtype == r.dtype == jnp.float32 and np.isfinite(np.asarray(r)).all()
    assert np.array_equal(np.asarray(ended), np.asarray(done)) and np.asarray(done).any()
    if task == "PhalangeTrack":
        assert np.nonzero(np.asarray(ended))[0].tolist() == [599] and bool(trunc[599])
    g = GymnaxToGymWrapper(env, params)
    assert g.reset(seed=0)[0].shape == (inner.obs_size,)
    v = GymnaxToVectorGymWrapper(env, num_envs=3, params=params)
    v.reset(seed=0)
    assert v.step(np.full((3, inner.num_actions), 0.1))[0].shape == (3, inner.obs_size)


# ---------------------------------------------------------------- variants (EnvParams)


# The options on the phalange in CI and on the finger (its 81-state plant compiles for
# ~30 s) in the slow suite: the same code, over n MTUs and N segments.
@pytest.fixture(
    scope="module",
    params=["PhalangeTrack", pytest.param("FingerTrack", marks=pytest.mark.slow)],
)
def variant_env(request):
    return getattr(envs, request.param)()


@pytest.fixture(scope="module")
def run_variant(variant_env):
    """(obs (T+1, obs), start state, states (T,), termination reasons (T,)) of the steps of
    `actions` (T, n) from the reset of `key` under `params`: one compiled program for
    every variant (T = 40 throughout)."""
    env = variant_env

    @jax.jit
    def run(params, key, actions):
        obs, s = env.reset(key, params)

        def body(s, xs):
            k, a = xs
            o, s, *_, info = env.step_env(k, s, a, params)
            return s, (o, s, info["termination_reason"])

        keys = jax.random.split(jax.random.fold_in(key, 7), actions.shape[0])
        _, (o, ss, reason) = jax.lax.scan(body, s, (keys, actions))
        return jnp.concatenate([obs[None], o]), s, ss, reason

    return run


def _n_mtu(env):
    return env.default_params.physics.n_mtu


def _actions(env, n=40, seed=0):
    return jnp.asarray(np.random.default_rng(seed).uniform(0.05, 0.2, (n, _n_mtu(env))))


def _sensory(state):
    """The sensory blocks of the observation (those the delay and the noise act on)."""
    return slice(0, state.sensed.shape[-1])


def test_variants_are_off_by_default(variant_env, run_variant):
    """Default params draw nothing: the episode's physics is the nominal one, value for
    value, and the observation is the plant's own (as `observe` read it before)."""
    from jaxphal.envs import _env

    params = variant_env.default_params
    obs, s0, ss, _ = run_variant(params, jax.random.PRNGKey(3), _actions(variant_env))
    nominal = jax.tree_util.tree_leaves(params.physics)
    episode = jax.tree_util.tree_leaves(_env.plant_physics(s0, params))
    assert all(np.array_equal(np.broadcast_to(a, np.shape(b)), b) for a, b in zip(nominal, episode))
    at = variant_env.obs_layout()
    last = jax.tree_util.tree_map(lambda x: x[-1], ss)
    r = phys.readout(last.plant, params.physics)
    # (compiled in the scan, and eagerly here: equal to round-off)
    np.testing.assert_allclose(obs[-1][at["force"]], r.f_se / params.f_max, rtol=1e-12)
    assert int(params.delay) == 0 and float(params.obs_noise) == 0.0


def test_delay_shows_the_sensors_of_k_steps_ago(variant_env, run_variant):
    """With delay k the sensory blocks at step t are the undelayed run's at t - k (the
    start's before that); the goal, last action and phase are not delayed; the plant is
    the same. delay is traced: both runs share one compiled program."""
    key, acts, k = jax.random.PRNGKey(1), _actions(variant_env), 3
    base = variant_env.default_params
    delayed = eqx.tree_at(lambda p: p.delay, base, jnp.asarray(k, jnp.int32))
    o0, _, s0, _ = run_variant(base, key, acts)
    compiled = run_variant._cache_size()
    o3, _, s3, _ = run_variant(delayed, key, acts)
    assert run_variant._cache_size() == compiled
    sens = _sensory(s0)
    o0, o3 = np.asarray(o0), np.asarray(o3)
    np.testing.assert_array_equal(o3[k:, sens], o0[:-k, sens])
    np.testing.assert_array_equal(o3[:k, sens], np.broadcast_to(o0[0, sens], (k, sens.stop)))
    np.testing.assert_array_equal(o3[:, sens.stop :], o0[:, sens.stop :])
    np.testing.assert_array_equal(np.asarray(s3.plant.real.p), np.asarray(s0.plant.real.p))
    with pytest.raises(ValueError, match=r"delay: must be a whole number .* max_delay = 10"):
        variant_env.make_params(delay=11)


def test_obs_noise_is_gaussian_on_the_sensory_blocks_only(variant_env, run_variant):
    """Noise of std sigma on the sensory blocks (measured std within 10 %, mean within
    3 standard errors of 0), none on the others, and the plant unchanged."""
    key, acts, sigma = jax.random.PRNGKey(2), _actions(variant_env), 0.05
    base = variant_env.default_params
    noisy = eqx.tree_at(lambda p: p.obs_noise, base, jnp.asarray(sigma))
    clean, _, s0, _ = run_variant(base, key, acts)
    obs, _, s1, _ = run_variant(noisy, key, acts)
    stop = _sensory(s0).stop
    d = (np.asarray(obs) - np.asarray(clean))[:, :stop].ravel()
    assert abs(d.std() / sigma - 1) < 0.1 and abs(d.mean()) < 3 * sigma / np.sqrt(d.size)
    np.testing.assert_array_equal(np.asarray(obs)[:, stop:], np.asarray(clean)[:, stop:])
    np.testing.assert_array_equal(np.asarray(s1.plant.real.p), np.asarray(s0.plant.real.p))


def test_weakness_scales_the_force_and_keeps_the_start(variant_env, run_variant):
    """strength s_i: F_CF = f_max s_i a_i (the plant advanced by jaxphal.plant with those
    forces); a0 = F_0 / (f_max s_i) for the start's holding forces F_0 (the phalange's:
    F_PT), so the start still holds: F_SE stays F_0."""
    env = variant_env
    strength = np.resize([1.0, 0.5, 0.8], _n_mtu(env))
    weak, intact = env.make_params(strength=strength), env.default_params
    f_max = float(weak.f_max)
    np.testing.assert_allclose(np.asarray(weak.a0) * strength, intact.a0, rtol=1e-12)
    if _n_mtu(env) == 4:  # the phalange: held upright by the pre-tension
        f_pt = float(weak.physics.controller.pretension)
        np.testing.assert_allclose(np.asarray(intact.a0) * f_max, f_pt, rtol=1e-12)
    acts = _actions(env)
    _, s0, ss, _ = run_variant(weak, jax.random.PRNGKey(0), acts)
    want = phys.advance(
        s0.plant, f_max * strength * acts[0], weak.physics, weak.dt, env.n_sub, env.n_jac
    )
    # (compiled inside the scan and eagerly: equal to round-off, 3e-14 relative)
    np.testing.assert_allclose(ss.plant.real.p[0], want.real.p, rtol=1e-12, atol=1e-22)
    _, _, held, _ = run_variant(weak, jax.random.PRNGKey(0), jnp.tile(weak.a0, (40, 1)))
    f_se = np.asarray(
        phys.readout(jax.tree_util.tree_map(lambda x: x[-1], held).plant, weak.physics).f_se
    )
    f_0 = np.asarray(intact.a0) * f_max
    np.testing.assert_allclose(f_se, f_0, rtol=1e-3)


def _tendon_lengths(mtu, origins, via, insertions, rot, base):
    """Path lengths [m] in NumPy: origin, the used via points and the insertion, each
    from the body coordinates of its segment (-1: ground) through the segment's pose."""
    n = origins.shape[0]
    o_seg = mtu.origin_segment or (-1,) * n
    i_seg = mtu.insertion_segment or (0,) * n
    v_seg = mtu.via_segment or ((),) * n

    def world(seg, b):
        return b if seg < 0 else base[seg] + rot[seg] @ b

    lengths = []
    for i in range(n):
        points = [world(o_seg[i], origins[i])]
        points += [world(s, via[i, j]) for j, s in enumerate(v_seg[i])]
        points.append(world(i_seg[i], insertions[i]))
        lengths.append(sum(np.linalg.norm(b - a) for a, b in zip(points, points[1:])))
    return np.array(lengths)


def test_randomisation_draws_within_ranges_per_episode(variant_env, run_variant):
    """Per-episode draws in their ranges, different between episodes; the episode's
    tendons are the offset attachment points' (rest lengths against a NumPy
    computation from the body poses); the episode runs."""
    from jaxphal.envs import _env

    env = variant_env
    n_mtu, n_seg = _n_mtu(env), env.default_params.physics.n_segment
    rnd = dict(mass=(0.8, 1.2), kse=(0.7, 1.3), attachment=5e-4)
    params = env.make_params(randomise=rnd)
    keys = jax.random.split(jax.random.PRNGKey(4), 8)
    draws = jax.vmap(lambda k: env.reset(k, params)[1].draw)(keys)
    mass, kse = np.asarray(draws.mass), np.asarray(draws.kse)
    assert mass.shape == (8, n_seg) and kse.shape == (8, n_mtu)
    assert (0.8 <= mass).all() and (mass <= 1.2).all() and len(np.unique(mass)) == 8 * n_seg
    assert (0.7 <= kse).all() and (kse <= 1.3).all() and len(np.unique(kse)) == 8 * n_mtu
    for off in (draws.origins, draws.via, draws.insertions):
        off = np.asarray(off)
        assert off.size == 0 or 2.5e-4 < np.abs(off).max() <= 5e-4
    obs, s0, _, reason = run_variant(params, keys[0], _actions(env))
    m, d = params.physics.mtu, s0.draw
    y = phys.readout(s0.plant, params.physics)
    rot = np.asarray(y.rot).reshape(n_seg, 3, 3)
    base = np.asarray(y.base).reshape(n_seg, 3)
    drawn = [
        np.asarray(a) + np.asarray(b)
        for a, b in ((m.origins, d.origins), (m.via, d.via), (m.insertions, d.insertions))
    ]
    np.testing.assert_allclose(
        np.asarray(s0.rest_length), _tendon_lengths(m, *drawn, rot, base), rtol=1e-12
    )
    nominal = _tendon_lengths(
        m, np.asarray(m.origins), np.asarray(m.via), np.asarray(m.insertions), rot, base
    )
    assert np.abs(np.asarray(s0.rest_length) - nominal).max() > 1e-5  # the draw moved them
    ep = _env.plant_physics(s0, params)
    np.testing.assert_allclose(np.asarray(ep.mtu.kse), np.asarray(m.kse) * np.asarray(d.kse))
    # The episode runs: on the phalange to its end; the finger, which open-loop
    # activations throw out of its joint range within ~0.1 s, ends on that range.
    reason = np.asarray(reason)
    ended = np.flatnonzero(reason)
    end = ended[0] if ended.size else len(reason)
    assert np.isfinite(np.asarray(obs)[: end + 2]).all()
    if n_seg == 1:
        assert not ended.size
    else:
        assert not ended.size or reason[end] == envs.REASONS.index("joint_range")


@pytest.mark.parametrize(
    "task",
    [pytest.param(t, marks=pytest.mark.slow) if t.startswith("Finger") else t for t in envs.IDS],
)
def test_sb3_env_checker_passes_without_warnings(task):
    """Stable-Baselines3's `check_env` on every id, its warnings as errors (skipped
    without the sb3 extra)."""
    pytest.importorskip("stable_baselines3", reason="the sb3 extra is not installed")
    import warnings

    from stable_baselines3.common.env_checker import check_env

    env = gym.make(envs.IDS[task])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, warn=True)


def test_pd_cns_on_a_drawn_plant_starts_at_the_pretension(track):
    """The PD CNS calibrates to a drawn plant's rest lengths: its first command is the
    pre-tension on every MTU as on the nominal plant, though the drawn attachment points
    (up to 1 mm) change the tendon lengths by far more than F_PT / K_P (0.1 mm)."""
    params = track.make_params(randomise={"attachment": 1e-3})
    _, s = track.reset(jax.random.PRNGKey(0), params)
    nominal = phys.readout(params.plant0, params.physics).length
    assert np.abs(np.asarray(s.rest_length - nominal)).max() > 2e-4
    cns = policies.pd_cns()
    a, _ = jax.jit(cns.act)(None, cns.init(params), None, s, params)
    f_pt = float(params.physics.controller.pretension)
    np.testing.assert_allclose(np.asarray(a) * float(params.f_max), f_pt, rtol=0.01)


def test_at_interval_keeps_the_substeps_and_jacobians(track):
    """`at_interval(dt)` (`jaxphal train --dt`): a PhalangeTrack at 20 ms takes the
    default's 5 ms substeps with a Jacobian every 10 ms, so one 20 ms interval moves the
    plant as two 10 ms intervals do; a finger at 2 ms keeps its 1 ms substeps, each with
    its Jacobian; an interval that is not a whole number of substeps is refused."""
    assert envs.PhalangeTrack.at_interval(0.01) == track
    coarse = envs.PhalangeTrack.at_interval(0.02)
    assert (coarse.n_sub, coarse.n_jac) == (4, 2)
    fine = envs.FingerPose.at_interval(0.002)
    assert (fine.n_sub, fine.n_jac) == (2, 2)
    for bad in (0.003, 0.0, -0.01, math.nan, math.inf, 1e6):
        with pytest.raises(ValueError, match="^dt: must be a whole multiple of Phal.*5 ms"):
            envs.PhalangeTrack.at_interval(bad)
    from jaxphal.train import ppo

    assert ppo.PPOConfig(dt=0.01).dt is None  # the default interval, said another way
    env, params = ppo.interval_env("PhalangeTrack", 0.02)  # what training runs
    assert env == coarse and float(params.dt) == 0.02
    params = track.default_params
    f_cf = params.a0 * params.f_max * jnp.array([1.5, 0.5, 1.5, 0.5])  # moves the plant
    step = jax.jit(phys.advance, static_argnums=(3, 4, 5))
    once = step(params.plant0, f_cf, params.physics, 0.02, coarse.n_sub, coarse.n_jac)
    twice = params.plant0
    for _ in range(2):
        twice = step(twice, f_cf, params.physics, 0.01, track.n_sub, track.n_jac)
    moved = jnp.max(jnp.abs(once.real.r_c - params.plant0.real.r_c))
    assert moved > 1e-6  # [m]
    for a, b in zip(jax.tree.leaves(once), jax.tree.leaves(twice)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
