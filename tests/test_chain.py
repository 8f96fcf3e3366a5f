"""Chains of segments (docs/model.md Sec. 11): the finger's configs, its invariants,
a chain's static equilibrium against a separately solved torque balance, and the
one-line errors for bad chain input."""

from __future__ import annotations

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
from jaxphal._config import ConfigError
from jaxphal._figures import sweep_figures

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


@pytest.mark.parametrize(
    "case, track_mm",
    [("finger", TRACK_MM), ("finger_tap", TRACK_MM), ("finger_circumduction", TRACK_JUMP_MM)],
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
    ({"command.offsets": [[0.0, 0.0, 0.001]]}, "command.offsets: offsets the tip path"),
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
