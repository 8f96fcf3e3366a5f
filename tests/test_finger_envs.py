"""The finger tasks (FingerPose, FingerReach, FingerTrack): Gymnasium conformance,
parity of the adapters with the functional env, the start equilibrium, the drawn
tasks against an independent forward kinematics, and the PD CNS on the chain."""

from __future__ import annotations

import os
import subprocess
import sys

import equinox as eqx
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.spatial.transform import Rotation

from conftest import integrator_errors
from jaxphal import envs
from jaxphal import plant as phys
from jaxphal.envs import _finger_tasks as ft
from jaxphal.envs import policies

# CI time: every finger env compiles its 81-state plant (20-35 s each); the whole file
# runs in the slow suite.
pytestmark = pytest.mark.slow

FINGER = ("FingerPose", "FingerReach", "FingerTrack")
# The PD CNS (the finger config's K_P = 6.7e3 N/m, R_D = 20 N s/m at 1 ms control)
# through the full grasp in 1.5 s: RMS joint-angle error over the free axes, mean over
# the episode [deg]. Measured 0.083 (0.40 for half the grasp in 0.8 s; K_P = 1e3: 0.83).
PD_POSTURE_DEG = 0.15
# The finger's default integrator (10 ms, ten ROS2 substeps, a Jacobian each) against
# Kvaerno5 at rtol 1e-9 on the same plant and held activations: tip error [mm] over a
# 0.3 s open-loop run in which the tip moves 6.7 mm. Measured 0.063 mm.
INTEGRATOR_TIP_TOL_MM = 0.1


@pytest.fixture(scope="module")
def track():
    return envs.FingerTrack()


# ~35 s each: FingerTrack in the default suite, the others (the same code but their
# tasks and goal blocks) in the slow one.
@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) for n in FINGER[:2]] + ["FingerTrack"]
)
def test_gymnasium_env_checker(name):
    env = gym.make(envs.IDS[name], render_mode="rgb_array")
    check_env(env.unwrapped)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (6,), np.float32)
    env.reset(seed=0)
    image = env.render()
    assert image.dtype == np.uint8 and image.ndim == 3 and image.std() > 0
    env.close()


@pytest.mark.slow
def test_vector_env_resets_as_the_functional_env(track):
    """Slow (~30 s of compiling). (The Gymnasium adapter's steps are checked against the
    functional env's in test_envs.py for FingerTrack too, also slow.)"""
    params = track.default_params
    venv = envs.PhalangeVectorEnv(3, "FingerTrack", params=params)
    v_obs, _ = venv.reset(seed=5)
    key, k = jax.random.split(envs.reset_key(np.random.default_rng(5)))
    f_obs, _ = jax.vmap(track.reset, (0, None))(jax.random.split(k, 3), params)
    assert np.array_equal(v_obs, np.asarray(f_obs, np.float32))
    obs, reward, term, trunc, info = venv.step(np.full((3, 6), -0.8))
    assert obs.shape == (3, track.obs_size) and np.isfinite(info["posture_error_deg"]).all()


_BATCH_STEPS = """
import numpy as np
from jaxphal import envs
venv = envs.PhalangeVectorEnv(64, "FingerTrack")
venv.reset(seed=0)
for _ in range(2):
    obs, *_ = venv.step(np.zeros((64, 6)))
assert np.isfinite(obs).all()
"""


@pytest.mark.slow
def test_a_large_vector_env_steps_under_the_default_thread_pool():
    """64 finger envs under JAX's default CPU pool (PJRT_NPROC unset). Before the ROS2
    stage's solve was made to wait for the kink columns' solves, the first step hung
    (two batched LAPACK solves at once deadlock jaxlib's CPU kernels), 9 of 9 tries
    here; a subprocess, so a hang fails the test instead of the run. Slow: ~50 s."""
    env = {k: v for k, v in os.environ.items() if k != "PJRT_NPROC"}
    try:
        subprocess.run([sys.executable, "-c", _BATCH_STEPS], env=env, check=True, timeout=300)
    except subprocess.TimeoutExpired:
        pytest.fail("64 FingerTrack envs did not step within 300 s (the LAPACK deadlock)")


def _rotvec_chain_tip(angles, lengths):
    """Fingertip of a straight-at-rest chain along +y with joint rotation vectors
    `angles` (N, 3) in child axes: scipy's rotations, composed parent to child."""
    rot, tip = Rotation.identity(), np.zeros(3)
    for theta, length in zip(angles, lengths, strict=True):
        rot = rot * Rotation.from_rotvec(np.array(theta))
        tip = tip + rot.apply([0.0, length, 0.0])
    return tip


def test_drawn_tasks_lie_in_their_ranges_and_reach_targets_are_postures(track):
    params = track.default_params
    ph = params.physics.phalange
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    pose = envs.FingerPose()
    r = pose.default_params.ranges
    tasks = jax.vmap(lambda k: ft.sample_posture(k, r, ft.REACH))(keys)
    angles = np.asarray(tasks.angles)
    assert (angles >= np.asarray(r.low) - 1e-15).all() and (angles <= np.asarray(r.high)).all()
    # Free axes only (MCP x and z, PIP z, DIP z): the rest stay 0.
    assert np.all(angles.reshape(64, -1)[:, [1, 3, 4, 6, 7]] == 0.0)
    tips = np.asarray(jax.vmap(lambda a: ft.posture_tip(a, ph))(tasks.angles))
    ref = np.stack([_rotvec_chain_tip(a, np.asarray(ph.length)) for a in angles])
    assert np.abs(tips - ref).max() < 1e-12
    # Targets spread over the workspace (tens of mm), all within the finger's reach.
    assert np.ptp(tips, axis=0).max() > 0.03
    assert (np.linalg.norm(tips, axis=1) <= float(np.sum(ph.length)) + 1e-12).all()

    track_tasks = jax.vmap(lambda k: track.sample_task(k, params.ranges))(keys)
    kinds = np.asarray(track_tasks.kind)
    assert set(kinds) == {ft.GRASP, ft.TAP, ft.CIRCUMDUCTION}
    # Every motion starts from the straight finger at rest.
    at0 = jax.vmap(lambda t: ft.desired(t, 0.0))(track_tasks)
    assert np.abs(np.asarray(at0[0])).max() == 0.0 and np.abs(np.asarray(at0[1])).max() == 0.0


def test_start_state_is_the_held_straight_finger(track):
    """Episodes start straight (within 0.1 deg) at an equilibrium of the activations a0
    held: over 20 ms the fingertip moves < 1 um. (It is unstable: over 0.1 s it would
    move by ~0.5 mm, and with equal pre-tensions the finger curls.)"""
    params = track.default_params
    obs, s = track.reset(jax.random.PRNGKey(0), params)
    assert np.degrees(np.abs(np.asarray(s.plant.real.theta))).max() < 0.1
    assert np.ptp(np.asarray(params.a0)) > 0.01  # unequal: what holds a chain straight

    @jax.jit
    def held(s):
        step = lambda i, s: track.step_env(None, s, params.a0, params)[1]  # noqa: E731
        return jax.lax.fori_loop(0, 2, step, s)

    tips = [phys.readout(x.plant, params.physics).tip for x in (s, held(s))]
    assert np.abs(np.asarray(tips[1] - tips[0])).max() < 1e-6


def test_obs_layout_names_the_blocks(track):
    obs, s = track.reset(jax.random.PRNGKey(2), track.default_params)
    at = track.obs_layout()
    assert at["phase"].stop == track.obs_size == obs.shape[0] == 89
    assert at["angle"].stop - at["angle"].start == 4  # MCP abduction and flexion, PIP, DIP
    assert np.array_equal(np.asarray(obs[at["last_action"]]), np.asarray(s.last_action))
    reach = envs.FingerReach()
    assert reach.obs_layout()["desired_tip"].stop == reach.obs_layout()["last_action"].start


def _grasp_params(env, **overrides):
    """FingerTrack params with one motion: the shipped grasp at full scale, out from
    0.3 s over 1.5 s, held 0.3 s, back over 1.5 s."""
    p = env.params_for("grasp", **overrides)
    f = lambda *x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
    return eqx.tree_at(
        lambda p: (p.ranges.scale, p.ranges.t_start, p.ranges.rise, p.ranges.dwell, p.ranges.fall),
        p,
        (f(1.0, 1.0), f(0.3, 0.3), f(1.5, 1.5), f(0.3, 0.3), f(1.5, 1.5)),
    )


def test_integrator_matches_adaptive_solve(track):
    """The finger's fixed-step ROS2 against diffrax Kvaerno5 at tight tolerances on the
    same plant with the same activations held per interval (the pre-tension's a0 plus
    small waves), and its second order: 20 substeps (and Jacobians) per interval cut
    the error by more than 3x. (The held straight finger is unstable: over 0.3 s it
    folds, its joints turning by up to ~60 deg.)"""
    params = track.default_params
    t = np.arange(30) * 0.01
    waves = [(1.3, 0.0), (1.7, 1.0), (0.9, 2.0), (1.1, 3.0), (1.5, 4.0), (0.7, 5.0)]
    acts = np.asarray(params.a0) + 0.02 * np.stack(
        [np.sin(2 * np.pi * t / p + q) for p, q in waves], axis=1
    )
    n, j = track.n_sub, track.n_jac
    err, moved = integrator_errors(params, acts, ((n, j), (2 * n, 2 * j)))
    coarse, fine = err
    assert moved > 5.0  # a real motion (mm), not a hold
    assert coarse < INTEGRATOR_TIP_TOL_MM, f"ROS2 vs Kvaerno5: {err} mm over {moved:.3g} mm"
    assert fine < coarse / 3


def test_random_actions_end_at_the_joint_range_at_any_substeps():
    """Random activations throw the finger (which has no joint limits) out of a human
    finger's joint range within a few steps, and the episode ends there, before the
    motion gets too fast for 1 ms substeps: 40 substeps per 10 ms end every episode at
    the same step with the same return. (Without the range the default terminated 94 %
    of these episodes and 40 substeps 19 %: docs/rl.md.)"""
    runs = []
    for n in (10, 40):
        env = envs.FingerPose(n_sub=n, n_jac=n)
        runs.append(
            policies.rollout(
                env, policies.random_uniform(), env.default_params, jax.random.PRNGKey(1), 16
            )
        )
    coarse, fine = runs
    assert [envs.REASONS[i] for i in np.asarray(coarse["reason"])] == ["joint_range"] * 16
    np.testing.assert_array_equal(np.asarray(coarse["length"]), np.asarray(fine["length"]))
    assert np.abs(np.asarray(coarse["return"]) - np.asarray(fine["return"])).max() < 0.5


@pytest.mark.slow
def test_pd_cns_drives_the_finger_through_a_grasp():
    """The paper's virtual CNS on the chain (joint-driven virtual finger, one PD MTC per
    MTU, 1 ms control) follows a grasp of MCP/PIP/DIP to 60/70/45 deg. (At the default
    10 ms control these gains are unstable.) Slow: ~30 s."""
    env = envs.FingerTrack(n_sub=1, n_jac=1)
    params = _grasp_params(env, dt=0.001, horizon=3.8)
    pd = policies.rollout(env, policies.pd_cns(), params, jax.random.PRNGKey(0), 1)
    assert not bool(pd["terminated"][0])
    assert float(pd["mean_posture_error_deg"][0]) < PD_POSTURE_DEG
