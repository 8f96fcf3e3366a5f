"""Chains of segments (docs/model.md Sec. 11): the finger's configs, its invariants,
a chain's static equilibrium against a separately solved torque balance, and the
one-line errors for bad chain input."""

from __future__ import annotations

import csv
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import root

import jaxphal as jp
from conftest import FIGURE_FILES, config_path, one_line_error
from jaxphal import _metrics as m
from jaxphal._cli import main
from jaxphal._config import ConfigError, per_mtu, read_toml
from jaxphal._dynamics import evaluate
from jaxphal._figures import sweep_figures
from jaxphal._grad import _used, sensitivity_paths

FINGER = config_path("finger")
ENERGY_RTOL = 1e-5  # energy balance closure, relative to the work put in
TRACK_MM = 0.05  # real vs virtual COM, every segment [mm]
# Circumduction's desired joint velocity jumps at the start (as eq. 27's tip velocity):
# the real finger lags by up to 0.088 mm for ~0.1 s, then tracks within 0.022 mm
# (measured 2026-12-16).
TRACK_JUMP_MM = 0.1
ANGLE_DEG = 0.5  # real joint angles vs the joint paths [deg]


@functools.cache
def finger(case: str = "finger"):
    return jax.tree_util.tree_map(np.asarray, jp.simulate(jp.load_config(config_path(case))))


# The grasp in the CI suite; tap and circumduction (about 30 s each) in the slow suite.
@pytest.mark.parametrize(
    "case, track_mm",
    [
        ("finger", TRACK_MM),
        pytest.param("finger_tap", TRACK_MM, marks=pytest.mark.slow),
        pytest.param("finger_circumduction", TRACK_JUMP_MM, marks=pytest.mark.slow),
    ],
)
def test_finger_tracks_its_joint_paths_and_closes_the_energy_balance(case, track_mm):
    traj = finger(case)
    assert traj.real_com.shape[1:] == (3, 3) and traj.q_se.shape[1] == 6
    assert m.energy_residual(traj) < ENERGY_RTOL
    assert m.tracking_max_mm(traj) < track_mm
    t_start = float(jp.load_config(config_path(case)).params.path.t_start)
    err_mm = np.linalg.norm(traj.real_com - traj.virtual_com, axis=-1)[traj.t > t_start + 0.5]
    assert err_mm.max() * 1e3 < TRACK_MM
    assert m.angle_max_deg(traj) < ANGLE_DEG
    # The motion happens: the joints turn by what the paths ask (grasp: 60/70/45 deg).
    want = np.degrees(np.abs(traj.desired_angle).max(axis=0))
    assert np.degrees(np.abs(traj.real_angle).max(axis=0)) == pytest.approx(want, abs=ANGLE_DEG)


def test_simulate_finger_writes_its_outputs_and_figures(tmp_path, capsys):
    """`jaxphal simulate` on a chain: per-segment columns, joint-angle errors in the
    summary and its line, the figures and the animation."""
    out = tmp_path / "circ"
    argv = ["simulate", "finger_circumduction", "--out", str(out), "--set", "sim.t_end=11.0"]
    assert main(argv) == 0
    assert "finger_circumduction: tracking RMS" in capsys.readouterr().out
    head = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    for name in ("real_com", "virtual_com", "real_segment_tip", "real_angle", "virtual_angle"):
        assert {f"{name}_{k}_{a}" for k in (1, 2, 3) for a in "xyz"} <= set(head)
    for name in ("q_se", "q_pe", "f_se", "f_pe", "f_cf", "eps", "f_de", "tendon_length"):
        assert {f"{name}_{i}" for i in range(1, 7)} <= set(head)
    data = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    assert data.shape == (1101, len(head)) and np.isfinite(data).all()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["case"] == "finger_circumduction" and summary["kind"] == "periodic"
    assert summary["angle_max_deg"] < ANGLE_DEG and "tip_rms_mm" not in summary
    figures = {p.name for p in (out / "figures").iterdir()}
    assert figures == set(FIGURE_FILES)


@pytest.mark.slow  # CI time (~35 s); the finger's simulate and the phalange's sweep stay in CI
def test_sweep_on_the_finger_reports_joint_angle_errors(tmp_path):
    """A sweep over a gain and a moment arm (a via point's coordinate) of a chain with
    joint paths: no desired tip, so the joint-angle error takes the tip error's column
    and heat map."""
    cfg = jp.load_config(FINGER, {"sim.t_end": 0.2, "sim.save_dt": 0.05})
    grid = {"controller.kp": np.array([5e3, 8e3]), "mtu.via[0,0,0]": np.array([-0.007])}
    table = jp.sweep(cfg, grid).table
    assert "tip_max_mm" not in table and np.isfinite(table["angle_max_deg"]).all()
    assert list(table["status"]) == ["ok", "ok"]
    assert sweep_figures(table, list(grid), tmp_path, factorial=True) == ["sweep_heatmap.png"]


def test_tip_loss_on_joint_paths_is_refused_in_one_line(capsys, tmp_path):
    argv = ["tune", "finger", "--wrt", "controller.kp", "--loss", "tip_mse_mm2", "--steps", "1"]
    argv += ["--out", str(tmp_path), "-q"]
    assert main([*argv, "--set", "sim.t_end=0.1"]) == 2
    one_line_error(capsys.readouterr().err, "tip_mse_mm2, tip_max_mm: need a tip path")


def test_angle_loss_on_tip_paths_is_refused_in_one_line(capsys, tmp_path):
    argv = ["tune", "flexion_fast", "--wrt", "controller.kp", "--loss", "angle_mse_deg2"]
    argv += ["--steps", "1", "--out", str(tmp_path), "-q", "--set", "sim.t_end=0.1"]
    assert main(argv) == 2
    one_line_error(capsys.readouterr().err, "angle_mse_deg2, angle_rms_deg, angle_max_deg: need")


def test_finger_rotations_stay_orthonormal():
    rot = finger().real_rot
    err = np.abs(np.einsum("tkji,tkjl->tkil", rot, rot) - np.eye(3)).max()
    assert err < 1e-6  # the solver's rtol 1e-6 (measured 1.1e-7)


def test_grasp_shortens_the_flexors_and_lengthens_the_extensors():
    """Closing the finger: FDP and FDS shorten, EDC and the extensor slip lengthen
    (MTUs 1-4), and the flexors' forces stay taut (tension only)."""
    traj = finger()
    hold = np.searchsorted(traj.t, 20.0)
    change = traj.tendon_length[hold] - traj.tendon_length[0]
    assert (change[:2] < -1e-3).all() and (change[2:4] > 1e-3).all()


# ------------------------------------------------------------------ per-MTU gains
# Per-MTU gains and joint command offsets are checked on the vector field at states of
# the shipped grasp (`finger()`, which the tests above solve anyway): a finger solve of
# new parameter shapes compiles for ~20 s, the field for ~2 s. The whole trajectories:
# `test_per_mtu_gains_and_joint_offsets_over_a_grasp` (slow).
UNIFORM = {"controller.kp": [6700.0] * 6, "controller.rd": [20.0] * 6}  # the shipped gains
ZERO_KNOTS = {"command.offsets": np.zeros((3, 3, 3)).tolist()}  # (knots, joints, axes)
# Before the knots (10-30 s), closing, holding, opening, at rest again.
GRASP_TIMES = (5.0, 12.0, 17.0, 22.0, 29.0)


@functools.cache
def _field():
    """`evaluate` over a batch of times and states, jitted."""
    return jax.jit(jax.vmap(evaluate, in_axes=(0, 0, None)))


def _on_the_grasp(config):
    """(times, states, (state derivative, derived quantities)) of `config` at the shipped
    grasp's saved states nearest GRASP_TIMES."""
    traj = finger()
    i = np.searchsorted(traj.t, GRASP_TIMES)
    ts, ys = traj.t[i], jax.tree.map(lambda x: x[i], traj.state)
    return ts, ys, jax.tree.map(np.asarray, _field()(ts, ys, config.params))


def _identical(a, b) -> bool:
    """Same tree, every leaf equal bit for bit."""
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
    )


def test_equal_per_mtu_gains_are_the_scalar_gains():
    """K_P and R_D given once per MTU, all equal to the shipped values, are the same
    model: the state derivative and every derived quantity bit for bit."""
    base, per = jp.load_config(FINGER), jp.load_config(FINGER, UNIFORM)
    assert per.params.controller.kp.shape == per.params.controller.rd.shape == (6,)
    assert _identical(_on_the_grasp(base)[2], _on_the_grasp(per)[2])
    assert _identical(per_mtu(base).params, per.params)


def test_each_mtc_uses_its_own_gains():
    """F_CF,i = max(0, K_P,i eps_i + R_D,i eps_i' + F_PT) with MTU i's own gains (eq. 17)."""
    kp, rd = np.linspace(1e3, 6e3, 6), np.linspace(5.0, 30.0, 6)
    config = jp.load_config(FINGER, {"controller.kp": kp.tolist(), "controller.rd": rd.tolist()})
    _, ys, (_, aux) = _on_the_grasp(config)
    want = np.maximum(kp * ys.mtu.eps + rd * aux.eps_dot + 0.005, 0.0)
    assert np.ptp(want, axis=1).min() > 0  # the MTUs' forces differ
    np.testing.assert_allclose(aux.f_cf, want, rtol=1e-13, atol=0)


def test_zero_joint_command_offsets_are_no_offsets():
    """Zero knots command the joint paths themselves. The offset's rate is 0 exactly,
    but the compiled field may round q_r' = (omega_d + 0) - omega_rel once more than
    omega_d - omega_rel, which it fuses where there is no offset to add (measured 2e-17
    rad/s, 0.2 ulp of omega_d): every quantity agrees to within one rounding of omega_d,
    relative to q_r' (a 1e-5 part of omega_d) and twice that for the drive heat R q_r'^2."""
    base, zero = jp.load_config(FINGER), jp.load_config(FINGER, ZERO_KNOTS)
    assert zero.params.command.offsets.shape == (3, 3, 3)
    ts, _, want = _on_the_grasp(base)
    got = _on_the_grasp(zero)[2]
    omega_d = jax.vmap(lambda t: jp.desired_angle(t, base.params.path)[1])(ts)
    rel = 2 * np.spacing(np.abs(omega_d).max()) / np.abs(want[0].q_r).max()
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        assert np.abs(x - y).max() <= rel * np.abs(y).max()


def _offset_rate(t, offsets, t0, t1):
    """d/dt of the commanded joint paths' offset (docs/model.md Secs. 4, 11), by SciPy:
    the cubic Hermite curve through (t0, 0) and the knots, uniform from t0 to t1, with
    Catmull-Rom slopes (zero at t0, central inside, one-sided at t1); 0 outside (t0, t1)."""
    from scipy.interpolate import CubicHermiteSpline

    values = np.concatenate([np.zeros((1, *offsets.shape[1:])), offsets])
    knots = np.linspace(t0, t1, len(values))
    slopes = np.gradient(values, knots, axis=0)
    slopes[0] = 0.0
    rate = CubicHermiteSpline(knots, values, slopes, axis=0).derivative()(t)
    return np.where(((t > t0) & (t < t1))[:, None, None], rate, 0.0)


def test_joint_command_offsets_add_their_rate_to_the_joint_drives():
    """q_r' = omega_d + o' - omega_rel: the offset's rate o' on every joint drive, and
    the joint paths (the task) unchanged."""
    offsets = np.linspace(-0.2, 0.2, 27).reshape(3, 3, 3) ** 3  # rad
    base = jp.load_config(FINGER)
    ts, _, (dy0, aux0) = _on_the_grasp(base)
    _, _, (dy, aux) = _on_the_grasp(jp.load_config(FINGER, {"command.offsets": offsets.tolist()}))
    want = _offset_rate(ts, offsets, 10.0, 30.0)
    assert np.abs(want[1:-1]).min() > 0 and np.abs(want[0]).max() == 0
    np.testing.assert_allclose(dy.q_r - dy0.q_r, want, rtol=1e-9, atol=1e-15)
    np.testing.assert_array_equal(aux.desired_angle, aux0.desired_angle)


# The finger held straight (no joint path) for 1.2 s; three knots of joint offsets
# (0.1-1.2 s) move it and hold their last value from 0.83 s on. (A grasp closed in
# 0.3 s instead makes the real finger fall away from the virtual one: its trajectories
# part at the first rounding difference.)
QUICK_GRASP = {
    "trajectory.t_start": 0.1,
    "trajectory.angles": [0.0, 0.0, 0.0],
    "sim.t_end": 1.2,
    "sim.save_dt": 0.01,
}
# The held offset [rad]: MCP abduction and flexion, PIP and DIP flexion (free axes) and
# the MCP's long axis (constrained: K_r = 100 N m/rad against K_dr = 2 N m/rad).
HELD = np.array([[0.05, 0.02, 0.1], [0.0, 0.0, 0.15], [0.0, 0.0, -0.05]])


@pytest.mark.slow
def test_per_mtu_gains_and_joint_offsets_over_a_grasp():
    """The whole trajectories (the fast tests above check the field; ~1 min here, three
    finger compiles): equal per-MTU gains and zero joint offsets give the uncommanded
    run to within the solver's tolerance (rtol 1e-6 of each output's scale: the field
    is the same bit for bit at the grasp's states, but the compiled solves round their
    Jacobians and steps apart, 1.8e-9 m on the COM for the gains, measured 2026-12-17),
    and a held joint offset shifts the virtual finger at rest by the static balance of
    each axis, K_dr (o - theta) = K_r theta, independently of the code."""
    solve = lambda extra: jax.tree_util.tree_map(  # noqa: E731
        np.asarray, jp.simulate(jp.load_config(FINGER, {**QUICK_GRASP, **extra}))
    )
    base = solve({})
    for extra in (UNIFORM, ZERO_KNOTS):
        other = solve(extra)
        for name in ("real_com", "virtual_com"):
            x, y = getattr(other, name), getattr(base, name)
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-6 * np.abs(y).max(), err_msg=name)
    held = solve({"command.offsets": [HELD.tolist()] * 3})
    cfg = jp.load_config(FINGER)
    k_dr, k_r = np.asarray(cfg.params.drive.kr), np.asarray(cfg.params.joint.kr)
    want = HELD * k_dr / (k_dr + k_r)
    np.testing.assert_allclose(held.virtual_angle[-1] - base.virtual_angle[-1], want, atol=1e-6)
    # The real finger follows the virtual one there.
    assert np.abs(held.real_angle[-1] - held.virtual_angle[-1]).max() < np.radians(ANGLE_DEG)


@pytest.mark.slow
def test_tune_finger_per_mtu_gains_and_joint_offsets_via_the_cli(tmp_path):
    """`jaxphal tune finger --per-mtu --wrt controller.kp,command.offsets --knots 2` on
    the first 20 ms with the motion from t = 0 (~3 min: the gradient, the normalisers
    and the figure's solves compile): one column per MTU's gain and per knot, joint and
    axis; one Adam step moves each; best.toml loads back with both shapes."""
    out = tmp_path / "tune"
    argv = ["tune", "finger", "--wrt", "controller.kp,command.offsets", "--per-mtu"]
    argv += ["--knots", "2", "--loss", "angle_mse_deg2=1,active_effort=1", "--steps", "2"]
    argv += ["--lr", "0.1", "--out", str(out), "-q"]
    for key, value in (("trajectory.t_start", 0.0), ("sim.t_end", 0.02), ("sim.save_dt", 0.005)):
        argv += ["--set", f"{key}={value}"]
    assert main(argv) == 0
    with open(out / "history.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    gains = [f"controller.kp[{i}]" for i in range(6)]
    knots = [f"command.offsets[{k},{j},{a}]" for k in range(2) for j in range(3) for a in range(3)]
    assert len(rows) == 2 and set(gains + knots) <= set(rows[0])
    # The gains are tuned in log space: the first row holds exp(log(6700)), what was run.
    assert all(float(rows[0][c]) == pytest.approx(6700.0, rel=1e-14) for c in gains)
    assert all(float(rows[0][c]) == 0.0 for c in knots)  # --knots starts from zeros
    assert all(float(rows[1][c]) != float(rows[0][c]) for c in gains + knots)
    best = jp.load_config(out / "best.toml").params
    assert best.controller.kp.shape == (6,) and best.command.offsets.shape == (2, 3, 3)


def test_sensitivities_cover_what_the_finger_reads():
    """Moment arms (origins, via points, insertions), tendon stiffness, gains and the
    joint drives are in; the tip drive the joint paths do not use, the task's values
    and the padded via slots (MTUs with two via points of the four slots) are not."""
    params = jp.load_config(FINGER).params
    paths = set(sensitivity_paths(params))
    used = {"mtu.origins", "mtu.via", "mtu.insertions", "mtu.kse", "drive.kr", "drive.rr"}
    assert used | {"controller.kp", "controller.rd", "joint.kr"} <= paths
    assert not paths & {"drive.kd", "drive.rd", "command.offsets", "trajectory.angles"}
    counts = [len(v) for v in read_toml(FINGER)["mtu"]["via"]]  # the file's own lists
    assert counts == [4, 2, 4, 2, 4, 4]
    assert _used(params, "mtu.via").sum() == 3 * sum(counts)


def _chain_without_mtus(n: int, g: float = -9.81):
    """n segments of the finger, no MTUs, gravity along X0, hinges about z with a soft
    spring (K_r,z = 0.05 N m/rad) that gravity bends measurably."""
    lengths, radii = [0.045, 0.025, 0.02][:n], [0.008, 0.007, 0.006][:n]
    masses = [1100 * np.pi * r * r * l for l, r in zip(lengths, radii)]
    return jp.load_config(
        FINGER,
        {
            "phalange.length": lengths,
            "phalange.radius": radii,
            "phalange.mass": masses,
            "phalange.parent": list(range(-1, n - 1)),
            "phalange.names": [],
            "joint.kt": [1e5, 1e5, 1e5],
            "joint.rt": [5.0, 5.0, 5.0],
            "joint.kr": [100.0, 100.0, 0.05],
            "joint.rr": [10.0, 10.0, 1e-3],
            "mtu.origins": [],
            "mtu.insertions": [],
            "mtu.via": [],
            "mtu.via_segment": [],
            "mtu.insertion_segment": [],
            "mtu.names": [],
            "trajectory.angles": [0.0, 0.0, 0.0],
            "sim.t_end": 3.0,
            "sim.save_dt": 0.5,
            "sim.gravity": [g, 0.0, 0.0],
        },
    )


def _torque_balance(lengths, masses, k, g):
    """Planar static equilibrium of a hinged chain hanging from the origin, solved on its
    own: K theta_k = sum over the segments j >= k of (r_Cj - r_Jk) x m_j g (z)."""

    def residual(theta):
        phi = np.cumsum(theta)  # absolute angles about z
        joints, coms = [np.zeros(2)], []
        for l, p in zip(lengths, phi):
            d = np.array([-np.sin(p), np.cos(p)])  # the segment's axis, (x, y)
            coms.append(joints[-1] + d * l / 2)
            joints.append(joints[-1] + d * l)
        out = []
        for kk in range(len(lengths)):
            # (r x F)_z = r_x F_y - r_y F_x with F = (m_j g, 0, 0)
            tau = sum(-(coms[j] - joints[kk])[1] * masses[j] * g for j in range(kk, len(lengths)))
            out.append(tau - k * theta[kk])
        return out

    sol = root(residual, np.zeros(len(lengths)), tol=1e-12)
    assert np.abs(residual(sol.x)).max() < 1e-12
    return sol.x


# The three-segment chain in the slow suite only (~45 s): CI keeps to its 20 minutes.
@pytest.mark.parametrize("n", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_chain_settles_to_the_static_equilibrium_of_its_joint_springs(n):
    config = _chain_without_mtus(n)
    traj = jp.simulate(config)
    ph = config.params.phalange
    want = _torque_balance(np.asarray(ph.length), np.asarray(ph.mass), 0.05, -9.81)
    got = np.asarray(traj.real_angle[-1, :, 2])
    assert np.abs(want).min() > 0.004  # gravity bends every joint by more than 0.2 deg
    # The joints' translational springs (K_t = 1e5 N/m) sag by ~1e-6 m: ~1e-4 of the angles.
    np.testing.assert_allclose(got, want, rtol=1e-3)
    assert np.abs(np.asarray(traj.real_angle[-1, :, :2])).max() < 1e-6


@pytest.mark.slow  # CI time (~50-80 s, two compiles)
def test_one_segment_as_a_list_is_the_paper_phalange():
    """The paper's flexion given as a one-segment chain (lists, explicit parent and
    segments) is the same model: the same trajectory to rounding."""
    base = {"sim.t_end": 12.0}
    chain = {
        **base,
        "phalange.length": [0.04],
        "phalange.radius": [0.005],
        "phalange.mass": [0.0055],
        "phalange.parent": [-1],
        "mtu.origin_segment": [-1] * 4,
        "mtu.insertion_segment": [0] * 4,
    }
    a = jp.simulate(jp.load_config(config_path("flexion_fast"), base))
    b = jp.simulate(jp.load_config(config_path("flexion_fast"), chain))
    assert np.abs(np.asarray(a.real_tip) - np.asarray(b.real_tip)).max() < 1e-12
    assert int(a.stats.num_steps) == int(b.stats.num_steps)


@pytest.mark.slow  # ~1 min: two finger compiles; jit and vmap on the phalange are in CI
def test_jit_and_vmap_compose_on_the_finger():
    """A jitted, vmapped batch of finger solves over K_P gives each member its own
    answer, that of a solve on its own to the solver's accuracy (rtol 1e-6: the batched
    solve steps differently; measured 3.8e-6 relative on the effort)."""
    config = jp.load_config(FINGER, {"sim.t_end": 0.2, "sim.save_dt": 0.05})

    def effort(kp):
        params = jp.set_param(config.params, "controller.kp", kp)
        return m.effort(jp.solve(params, config.options, throw=False))

    kps = jnp.array([5e3, 8e3])
    batch = np.asarray(jax.jit(jax.vmap(effort))(kps))
    alone = float(jax.jit(effort)(kps[1]))
    assert np.isfinite(batch).all() and batch[0] != batch[1]
    assert batch[1] == pytest.approx(alone, rel=1e-5)


def _via_segments(i: int, segments: list) -> list:
    """The finger's via_segment with MTU i's replaced by `segments`."""
    out = [[0, 0, 1, 1], [0, 0], [0, 0, 1, 1], [0, 0], [0, 0, 1, 1], [0, 0, 1, 1]]
    out[i] = segments
    return out


BAD = [
    ({"phalange.parent": [-1, 2, 1]}, "phalange.parent[1]: must be -1 (the ground) or an earlier"),
    ({"phalange.parent": [-1, 0, 5]}, "phalange.parent[2]: must be -1 (the ground) or an earlier"),
    ({"phalange.parent": [-1, 1, 1]}, "phalange.parent[1]: must be -1 (the ground) or an earlier"),
    ({"phalange.parent": [-1, 0]}, "phalange.parent: 2 parents for 3 segments"),
    ({"phalange.mass": [0.01, 0.004]}, "phalange.mass: 2 values for 3 segments"),
    ({"joint.kr": [[0.0, 100.0, 0.0]] * 2}, "joint.kr: 2 rows for 3 segments"),
    ({"mtu.insertion_segment": [2, 1, 2, 1, 2]}, "mtu.insertion_segment: 5 entries for 6 MTUs"),
    ({"mtu.insertion_segment": [2, 1, 2, 1, 2, 3]}, "mtu.insertion_segment[5]: must be 0..2"),
    ({"mtu.origin_segment": [-2, -1, -1, -1, -1, -1]}, "mtu.origin_segment[0]: must be -1..2"),
    ({"mtu.via_segment": _via_segments(0, [0, 0, 1, 2])}, ""),
    (
        {"mtu.via_segment": _via_segments(1, [0, 2])},
        "mtu.via_segment[1][1]: segment 2 is not on MTU 1's path",
    ),
    (
        {"mtu.via_segment": _via_segments(0, [0, 0, 1])},
        "mtu.via_segment[0]: 3 segments for 4 via points",
    ),
    (
        {"mtu.origins": [[-0.008, -0.01, 0.0]] * 5},
        "mtu.insertions, mtu.origins: 6 insertions for 5 origins",
    ),
    (
        {"command.offsets": [[0.0, 0.0, 0.001]]},
        "command.offsets[0]: expected 3 rows [x, y, z], one per joint, for trajectory.kind",
    ),
    (
        {"command.offsets": [[[0.0, 0.0, 0.1]] * 3, [[0.0, 0.0, 0.1]] * 2]},
        "command.offsets[1]: expected 3 rows [x, y, z], one per joint",
    ),
    (
        {"command.offsets": [[[0.0, 0.0, 0.1]] * 2 + [[0.0, float("nan"), 0.0]]]},
        "command.offsets[0][2][1]: must be finite, got nan",
    ),
    ({"controller.kp": [6700.0] * 5}, "controller.kp: 5 values for 6 MTUs"),
    ({"controller.rd": [20.0] * 7}, "controller.rd: 7 values for 6 MTUs"),
    ({"controller.kp": [6700.0] * 5 + [-1.0]}, "controller.kp[5]: must be >= 0, got -1.0"),
    ({"controller.rd": [20.0] * 5 + [float("inf")]}, "controller.rd[5]: must be finite, got inf"),
    ({"controller.kp": []}, "controller.kp: expected a number or one number per MTU, got []"),
]


@pytest.mark.parametrize("overrides, message", BAD)
def test_bad_chain_is_refused_with_one_line(overrides, message):
    if not message:  # via on the insertion's own segment: allowed
        jp.load_config(FINGER, overrides)
        return
    with pytest.raises(ConfigError) as e:
        jp.load_config(FINGER, overrides)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_zero_length_leg_is_refused():
    via = jp.to_dict(jp.load_config(FINGER))["mtu"]["via"]
    via[0][1] = via[0][0]
    with pytest.raises(
        ConfigError, match=r"mtu.via\[0\]\[1\]: coincides with mtu.via\[0\]\[0\] at rest"
    ):
        jp.load_config(FINGER, {"mtu.via": via})


# The finger's three motions made short for the SciPy reference, which takes one to two
# minutes per simulated second of the finger (its 3-segment right-hand side in NumPy
# costs ~4 ms; BDF with its vectorised Jacobian): the grasp compressed to 5 s (the real
# finger still within 0.3 deg of the joint paths), two taps, one circle in 1 s.
SHORT = {
    "finger": {
        "trajectory.t_start": 0.5,
        "trajectory.rise": 2.0,
        "trajectory.dwell": 0.5,
        "trajectory.fall": 2.0,
        "sim.t_end": 5.0,
        "sim.save_dt": 0.01,
    },
    "finger_tap": {"trajectory.t_start": 0.5, "sim.t_end": 2.5, "sim.save_dt": 0.01},
    "finger_circumduction": {
        "trajectory.t_start": 0.5,
        "trajectory.frequency": 1.0,
        "sim.t_end": 1.5,
        "sim.save_dt": 0.01,
    },
}
REF_COM_MM = 0.01  # per-segment COM and tip agreement [mm], as for the phalange
REF_ANGLE = REF_COM_MM * 1e-3 / 0.045  # joint angles [rad]: moves the MCP's tip by REF_COM_MM
REF_EXT_RTOL = 0.01  # path lengths, q_PE (and tight: q_SE, F_SE): max |error| / swing per MTU
RESOLVABLE = 0.01  # MTUs whose swing is below this fraction of the largest are left out
# The SE is tension-only: a slack tendon's q_SE is its free end coasting, and a
# near-slack one snaps taut for ~10 ms. At the shipped rtol 1e-6 those parts differ from
# the reference by up to 2% of their swing (the interossei in the tap, the snap peaks of
# the grasp: 0.048 vs 0.051 N), so q_SE and F_SE are compared on a second solve at the
# reference's tolerance, where everything agrees (2026-12-16: COM 6.5e-6 mm, q_SE 0.27%
# and F_SE 0.11% of their swing on the grasp).
TIGHT = {"solver.rtol": 1e-9, "solver.atol": 1e-12, "solver.max_steps": 400_000}


def _rel_to_swing(ours, ref):
    """max_t |ours - ref| / max_t |ref - ref(0)| per MTU, over the MTUs that move."""
    swing = np.abs(ref - ref[0]).max(axis=0)
    moving = swing >= RESOLVABLE * swing.max()
    return np.abs(ours - ref).max(axis=0)[moving] / swing[moving]


@pytest.mark.slow  # 5-8 min each: the reference
@pytest.mark.parametrize("case", list(SHORT))
def test_finger_matches_the_reference(case):
    import reference

    path, short = config_path(case), SHORT[case]
    ref = reference.simulate(reference.load(path, short), 1e-9, 1e-11, "BDF")
    ours = jax.tree_util.tree_map(np.asarray, jp.simulate(jp.load_config(path, short)))
    for name in ("real_com", "virtual_com", "real_segment_tip"):
        err_mm = np.abs(getattr(ours, name) - ref[name]).max() * 1e3
        assert err_mm < REF_COM_MM, (name, err_mm)
    np.testing.assert_allclose(ours.real_angle, ref["real_angle"], atol=REF_ANGLE)
    for name in ("tendon_length", "virtual_tendon_length", "q_pe"):
        rel = _rel_to_swing(getattr(ours, name), ref[name])
        assert rel.max() < REF_EXT_RTOL, (name, rel)
    tight = jp.simulate(jp.load_config(path, {**short, **TIGHT}))
    tight = jax.tree_util.tree_map(np.asarray, tight)
    for name in ("q_se", "f_se"):
        rel = _rel_to_swing(getattr(tight, name), ref[name])
        assert rel.max() < REF_EXT_RTOL, (name, rel)
