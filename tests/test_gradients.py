"""Gradients through the adaptive implicit solve: AD against central finite differences,
forward against reverse mode, tuning and sensitivities."""

import csv
import functools
import io
import json

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import jaxphal as jp
from conftest import config_path
from jaxphal import _metrics
from jaxphal._cli import main
from jaxphal._config import ConfigError, per_mtu
from jaxphal._grad import (
    Objective,
    ParamSpace,
    _names,
    rollout,
    sensitivities,
    tune,
    value_and_grad,
)
from jaxphal._solve import _Newton, _VeryChord
from jaxphal.files import csv_text

GRAD_RTOL = 1e-3  # AD vs central FD, relative
# AD at the default tolerances (rtol 1e-6) vs FD at tight ones: bounded by the solve's own
# accuracy, 0.1-0.3% for flexion (README), not by AD.
DEFAULT_TOL_GRAD_RTOL = 1e-2
RESOLVABLE = 1e-2  # components smaller than this fraction of the gradient are below FD noise
TIGHT = {
    "solver.rtol": 1e-10,
    "solver.atol": 1e-13,
    "solver.max_steps": 100_000,
    "solver.root_finder": "newton",  # chord can stall at this tolerance (see README)
    "sim.energy": False,
}


GAINS = ("controller.kp", "controller.rd")


def _loss(case, extra=(), wrt=GAINS, per_mtu_gains=False, metric="tracking_mse_mm2"):
    """The tight-tolerance `metric` as a function loss(z, mode) of the optimisation
    vector z of the parameters `wrt` (`ParamSpace`: log gains, scaled offsets), and the
    z of the config (`extra`: more config overrides, as (key, value) pairs)."""
    cfg = jp.load_config(config_path(case), {**TIGHT, **dict(extra)})
    if per_mtu_gains:
        cfg = per_mtu(cfg)
    space = ParamSpace.build(cfg.params, wrt)

    def loss(z, mode):
        traj = rollout(space.apply(cfg.params, z), cfg.options, mode=mode)
        return _metrics.LOSSES[metric](traj)

    return loss, space.to_z(cfg.params)


@functools.cache
def _tight_fns(case, extra=(), **kw):
    """`_loss` and its forward-mode gradient, jitted."""
    loss, _ = _loss(case, extra, **kw)
    return jax.jit(lambda z: loss(z, "forward")), jax.jit(jax.jacfwd(lambda z: loss(z, "forward")))


def _check_against_fd(case, zs, extra=(), h=1e-3, component_rtol=GRAD_RTOL, **kw):
    """AD against central differences with step `h` in each component of z (relative:
    log gains), at each z of `zs`: within GRAD_RTOL of the largest component, and each
    resolvable one within `component_rtol` of itself."""
    f, g = _tight_fns(case, extra, **kw)
    for z in zs:
        ad = np.asarray(g(z))
        fd = np.array([(f(z + e) - f(z - e)) / (2 * h) for e in h * jnp.eye(len(z))])
        assert np.isfinite(ad).all() and np.isfinite(fd).all()
        scale = np.abs(fd).max()
        assert np.abs(ad - fd).max() <= GRAD_RTOL * scale, (case, z, ad, fd)
        for i in np.nonzero(np.abs(fd) >= RESOLVABLE * scale)[0]:
            assert abs(ad[i] - fd[i]) <= component_rtol * abs(fd[i]), (case, z, i, ad, fd)


def _log_gains(points):
    """z = log(K_P, R_D) of each (K_P, R_D)."""
    return [jnp.log(jnp.array(p, dtype=float)) for p in points]


# flexion in the CI suite; the other cases (about a minute each) in the slow suite.
@pytest.mark.parametrize(
    "case",
    ["flexion", *(pytest.param(c, marks=pytest.mark.slow) for c in ("adduction", "circumduction"))],
)
def test_gain_gradients_match_finite_differences_at_reference(case):
    cfg = jp.load_config(config_path(case))
    _check_against_fd(case, _log_gains([(cfg.params.controller.kp, cfg.params.controller.rd)]))


@pytest.mark.slow
@pytest.mark.parametrize(
    "case, points",
    [
        # (K_P, R_D) = (3e4, 1) is left out: at rtol 1e-10 that lightly damped high-gain loop
        # makes the solver crawl (100k steps); it solves fine at the default tolerance.
        ("flexion", [(1e3, 1.0), (1e3, 100.0), (1e4, 10.0), (3e4, 100.0)]),
        ("adduction", [(1e3, 1.0), (3e4, 100.0)]),
        # Circumduction with K_P >= 1e3 drives tendons slack and chattering (F_SE hits 0,
        # thousands of steps): FD is ill-posed there, so its grid stays in the stable range.
        ("circumduction", [(10.0, 1.0), (200.0, 50.0)]),
    ],
)
def test_gain_gradients_match_finite_differences_across_gains(case, points):
    _check_against_fd(case, _log_gains(points))


# The finger's first 20 ms, the onset of the pre-tension: at rtol 1e-10 a forward-mode
# gradient of the 159-state chain costs ~16 s here, a reverse-mode one ~60 s.
FINGER_ONSET = (("sim.t_end", 0.02), ("sim.save_dt", 0.005))
# Its tracking error is ~2 um RMS, and the solve's error (~1e-12 m on the COM) is ~1e-6
# of the loss: a step of 1e-3 turns that into ~1e-3 of the gradient (FD moved by 0.7%
# between steps of 1e-3 and 1e-4), a step of 1e-2 into ~1e-4, with truncation as small
# (FD at 1e-2 and 3e-3 agree within 7e-4; measured 2026-12-16).
FINGER_FD_STEP = 1e-2


@pytest.mark.slow
def test_finger_gain_gradients_match_finite_differences_in_both_modes():
    """Forward mode against central differences, reverse mode against forward, on the
    chain (docs/model.md Sec. 11), at the tight tolerances of the phalange's checks."""
    _check_both_modes("finger", FINGER_ONSET, _log_gains([(6700.0, 20.0)])[0])


def _check_both_modes(case, extra, z, h=FINGER_FD_STEP, component_rtol=GRAD_RTOL, **kw):
    """Forward mode against central differences (step `h` in z), reverse mode against
    forward, at z."""
    _check_against_fd(case, [z], extra, h=h, component_rtol=component_rtol, **kw)
    _, forward = _tight_fns(case, extra, **kw)
    loss, _ = _loss(case, extra, **kw)
    reverse = jax.jit(jax.grad(lambda z: loss(z, "reverse")))
    np.testing.assert_allclose(reverse(z), forward(z), rtol=1e-7)


# Per MTU, each gain's share of the gradient is a sixth of the shared gain's, and at
# rtol 1e-10 forward mode is 9e-4 off the finite differences on it (d/dz along a
# random direction of the six log K_P: FD at steps 1e-2 to 4e-2, and a fourth-order
# stencil, agree within 1.5e-4 and do not move at rtol 1e-11, where forward mode comes
# to 1.6e-4 of them; measured 2026-12-17): the AD error of the adaptive solve, which
# shrinks with its tolerance. Hence rtol 1e-11 for the per-MTU checks. At rtol 1e-11
# the six K_P agree within 3.6e-4 (2026-12-17); the six R_D below.
FINGER_TIGHTER = (
    *FINGER_ONSET,
    ("solver.rtol", 1e-11),
    ("solver.atol", 1e-14),
    ("solver.max_steps", 400_000),
)
# With the motion from t = 0, one knot of joint offsets [rad] at 20 ms, 1 mrad on every
# joint and axis (z = offsets / 1 mrad: a z step of 1e-2 is 1e-5 rad).
FINGER_COMMANDED = (
    *FINGER_TIGHTER,
    ("trajectory.t_start", 0.0),
    ("command.offsets", ((((1e-3,) * 3,) * 3),)),
)


@pytest.mark.slow
def test_finger_per_mtu_gain_gradients_match_finite_differences_in_both_modes():
    """d tracking_mse_mm2 / d log K_P,i for each of the six MTUs at the shipped gains,
    both modes (as above; ~25 min at rtol 1e-11)."""
    kw = {"wrt": ("controller.kp",), "per_mtu_gains": True}
    _, z = _loss("finger", FINGER_TIGHTER, **kw)
    assert z.shape == (6,)
    _check_both_modes("finger", FINGER_TIGHTER, z, **kw)


# The six R_D need a smaller FD step than the K_P. Along log R_D of the EDC the loss
# bends within ~1e-2: central differences at steps 4e-2, 2e-2, 1e-2, 5e-3, 2e-3 and 1e-3
# give -7.66, -7.12, -6.72, -6.42, -6.24 and -6.28e-8 at rtol 1e-11, forward mode
# -6.250e-8 (2026-12-23). The 7.6 % gap once seen at a step of 1e-2 is that truncation,
# not AD. At a step of 2e-3 the six agree within 4.5e-4 of the largest component, and
# within 2.0e-3 of themselves for the EDC (4.6 % of the largest) and the PI (20 %): as
# far as either side resolves them (forward mode moves 2 % on the EDC between rtol 1e-10
# and 1e-11, FD 0.6 % between steps 2e-3 and 1e-3). Hence 3e-3 for each component.
FINGER_RD_FD_STEP = 2e-3
FINGER_RD_COMPONENT_RTOL = 3e-3


@pytest.mark.slow
def test_finger_per_mtu_damping_gradients_match_finite_differences_in_both_modes():
    """d tracking_mse_mm2 / d log R_D,i for each of the six MTUs at the shipped gains,
    both modes (as above, at the step and per-component tolerance just stated)."""
    kw = {"wrt": ("controller.rd",), "per_mtu_gains": True}
    _, z = _loss("finger", FINGER_TIGHTER, **kw)
    assert z.shape == (6,)
    _check_both_modes(
        "finger",
        FINGER_TIGHTER,
        z,
        h=FINGER_RD_FD_STEP,
        component_rtol=FINGER_RD_COMPONENT_RTOL,
        **kw,
    )


@pytest.mark.slow
def test_finger_joint_offset_gradients_match_finite_differences_in_both_modes():
    """d angle_mse_deg2 (the real joints against the joint paths) / d offset for one
    knot of joint command offsets (3 joints x 3 axes), both modes (as above)."""
    kw = {"wrt": ("command.offsets",), "metric": "angle_mse_deg2"}
    _, z = _loss("finger", FINGER_COMMANDED, **kw)
    assert z.shape == (9,)
    _check_both_modes("finger", FINGER_COMMANDED, z, **kw)


def _toy_root(finder, a):
    """Root y of log1p(a y) + 4.5 a = 0 from y = 0, and the solve's result."""
    fn = lambda y, a: jnp.log1p(a * y) + 4.5 * a
    sol = optx.root_find(fn, finder(1e-8, 1e-8), jnp.array(0.0), a, throw=False, max_steps=64)
    return sol.value, sol.result._value


@pytest.mark.parametrize("finder", [_Newton, _VeryChord])
def test_failed_stage_solve_has_finite_root_and_tangent(finder):
    # For a = 1 the first iterate is y = -4.5, where log1p is NaN: the solve fails (in an
    # RK stage diffrax then rejects the step), and the implicit-function tangent must
    # stay finite: with NaN there lineax raises inside the gradient (upstream finders do).
    fn = jax.jit(lambda a: jax.jvp(lambda a: _toy_root(finder, a), (a,), (jnp.ones(()),)))
    (y, result), (dy, _) = fn(jnp.array(1.0))
    assert result != optx.RESULTS.successful._value and y == 0.0 and np.isfinite(dy)


def test_successful_stage_solve_is_unchanged():
    a = 0.1
    (y, result), (dy, _) = jax.jvp(
        lambda a: _toy_root(_Newton, a), (jnp.array(a),), (jnp.ones(()),)
    )
    y_true = np.expm1(-4.5 * a) / a
    dy_true = -(y_true + 4.5 * np.exp(-4.5 * a)) / a  # implicit function theorem
    assert result == optx.RESULTS.successful._value
    np.testing.assert_allclose([y, dy], [y_true, dy_true], rtol=1e-7)


@pytest.mark.slow  # CI time (~45 s); the FD check at the reference gains stays in CI
def test_gradient_survives_a_failed_stage_solve():
    # At these gains (where a `tune --lr 0.2` run stopped) a stage solve of a rejected
    # step diverges at the default tolerances, and both modes used to raise inside the
    # tangent solve. The forward-mode gradient must be finite and agree with central
    # differences of the tight-tolerance loss to within the default tolerances' accuracy.
    kp, rd = 3758.146579122391, 35.03135080519894
    cfg = jp.load_config(config_path("flexion"), {"controller.kp": kp, "controller.rd": rd})
    _, grad, _, _ = value_and_grad(
        cfg, ["controller.kp"], Objective.parse("tracking_mse_mm2"), "forward"
    )
    ad = kp * float(grad["controller.kp"])  # d loss / d log K_P
    f, _ = _tight_fns("flexion")
    z, e = jnp.log(jnp.array([kp, rd])), jnp.array([1e-3, 0.0])
    fd = float((f(z + e) - f(z - e)) / 2e-3)
    assert np.isfinite(ad) and ad == pytest.approx(fd, rel=DEFAULT_TOL_GRAD_RTOL)


# Shared by the two tests below, so the CLI's forward-mode gradient is the one already
# compiled (through the session's cache; `jaxphal grad`'s default loss differs).
MODES_CASE = ("circumduction", {"sim.t_end": 30.0, "sim.save_dt": 0.5})
MODES_WRT = ["controller.kp", "controller.rd", "drive.kd"]


def test_forward_and_reverse_modes_agree():
    cfg = jp.load_config(config_path(MODES_CASE[0]), MODES_CASE[1])
    wrt = MODES_WRT
    objective = Objective.parse("default")
    v_f, g_f, mode_f, _ = value_and_grad(cfg, wrt, objective, "forward")
    v_r, g_r, mode_r, _ = value_and_grad(cfg, wrt, objective, "reverse")
    assert (mode_f, mode_r) == ("forward", "reverse")
    np.testing.assert_allclose(float(v_f), float(v_r), rtol=1e-12)
    for k in wrt:
        assert np.isfinite(g_f[k]) and g_f[k] != 0
        np.testing.assert_allclose(g_f[k], g_r[k], rtol=1e-7)


def test_short_tuning_run_decreases_objective(tmp_path):
    cfg = jp.load_config(config_path("circumduction"), {"sim.t_end": 30.0, "sim.save_dt": 0.5})
    info = tune(
        cfg,
        ["controller.kp", "controller.rd"],
        Objective.parse("default"),
        steps=4,
        out=tmp_path,
        progress=False,
    )
    assert info["best_loss"] < 0.99 * info["initial_loss"]
    history = np.loadtxt(tmp_path / "history.csv", delimiter=",", skiprows=1)
    assert history.shape[0] == 4 and history[-1, 1] < history[0, 1]
    again = jp.load_config(tmp_path / "best.toml")  # a complete config simulate can run
    assert float(again.params.controller.kp) == pytest.approx(info["best"]["controller.kp"])
    assert (tmp_path / "loss_curve.png").stat().st_size > 0


@pytest.mark.slow  # CI time (~45 s); a short tuning run stays in CI
def test_tuning_stops_on_non_finite_loss_and_keeps_best(tmp_path, capsys):
    # Tracking alone favours higher gains; a huge learning rate throws K_P from 50 to
    # ~1000 N/m, where circumduction's tendons
    # chatter slack/taut and the solve runs out of steps: the loss is non-finite, the run
    # stops with a one-line message, and the best-so-far config stays on disk.
    code = main(
        [
            "tune",
            str(config_path("circumduction")),
            "--wrt",
            "controller.kp",
            "--loss",
            "tracking_mse_mm2",
            "--steps",
            "5",
            "--lr",
            "3",
            "--out",
            str(tmp_path),
            "-q",
            "--set",
            "solver.max_steps=1500",
            "--set",
            "sim.t_end=30.0",
        ]
    )
    err = capsys.readouterr().err
    assert code == 1 and "non-finite loss" in err and len(err.strip().splitlines()) == 1
    history = np.loadtxt(tmp_path / "history.csv", delimiter=",", skiprows=1, ndmin=2)
    assert history.shape[0] >= 2 and np.isfinite(history[0, 1])
    kept = jp.load_config(tmp_path / "best.toml")
    assert float(kept.params.controller.kp) == pytest.approx(50.0)


def test_one_mtus_gain_is_one_log_parameter():
    """An indexed path (`--per-mtu --wrt controller.kp[2]`) gets its leaf's schema: one
    number, in log space as the gain is positive."""
    cfg = per_mtu(jp.load_config(config_path("flexion_fast")))
    space = ParamSpace.build(cfg.params, ["controller.kp[2]", "controller.rd"])
    assert (space.shapes, space.log, space.size) == (((), (4,)), (True, True), 5)
    assert _names(space) == ["controller.kp[2]", *(f"controller.rd[{i}]" for i in range(4))]


@pytest.mark.parametrize(
    "option, message",
    [({"lr": -1.0}, "--lr: must be > 0"), ({"clip": 0.0}, "clip: must be > 0")],
)
def test_tune_refuses_bad_optimiser_settings_before_compiling(tmp_path, option, message):
    cfg = jp.load_config(config_path("flexion_fast"))
    with pytest.raises(ConfigError, match=f"^{message}"):
        tune(cfg, ["controller.kp"], Objective.parse("default"), 1, tmp_path, **option)
    assert list(tmp_path.iterdir()) == []


def test_history_columns_of_a_matrix_leaf_stay_one_field_each():
    """A (K, 3) leaf's columns are named command.offsets[k,j]: the CSV quotes them, so
    a reader gets one field per column back (the end-to-end run below is slow)."""
    cfg = jp.load_config(
        config_path("flexion_fast"), {"command.offsets": np.zeros((2, 3)).tolist()}
    )
    names = _names(ParamSpace.build(cfg.params, ["controller.kp", "command.offsets"]))
    offsets = [f"command.offsets[{k},{j}]" for k in range(2) for j in range(3)]
    assert names == ["controller.kp", *offsets]
    rows = [[0, 1.5, *range(7)], [1, 0.25, *np.linspace(0, 1, 7)]]
    back = list(csv.reader(io.StringIO(csv_text(["step", "loss", *names], rows))))
    assert back[0] == ["step", "loss", *names]
    assert [[float(x) for x in r] for r in back[1:]] == [[float(x) for x in r] for r in rows]


@pytest.mark.slow  # CI time (~100 s: compiles the 6-tangent gradient); the format is above
def test_trajectory_tuning_writes_a_parseable_history(tmp_path):
    """`--wrt command.offsets` tunes a (K, 3) leaf: its columns are named
    command.offsets[k,j], so history.csv must quote them to stay one field each."""
    code = main(
        [
            "tune",
            str(config_path("flexion_fast")),
            "--wrt",
            "command.offsets",
            "--knots",
            "2",
            "--loss",
            "tip_mse_mm2=1,active_effort=1e-3",
            "--lr",
            "0.01",
            "--steps",
            "2",
            "--out",
            str(tmp_path),
            "-q",
        ]
    )
    assert code == 0
    with open(tmp_path / "history.csv", newline="") as f:
        rows = list(csv.reader(f))
    offsets = [f"command.offsets[{k},{j}]" for k in range(2) for j in range(3)]
    assert [c for c in rows[0] if c.startswith("command.offsets")] == offsets
    assert len(rows) == 3 and all(len(r) == len(rows[0]) for r in rows)
    cols = [rows[0].index(c) for c in offsets]
    assert all(float(rows[1][c]) == 0.0 for c in cols)  # --knots starts from zeros
    assert all(abs(float(rows[2][c])) > 0.0 for c in cols)  # one Adam step moved each


def test_grad_cli_prints_the_librarys_gradient(capsys):
    case, overrides = MODES_CASE
    cfg = jp.load_config(config_path(case), overrides)
    value, grads, _, _ = value_and_grad(cfg, MODES_WRT, Objective.parse("default"), "auto")
    sets = [a for k, v in overrides.items() for a in ("--set", f"{k}={v!r}")]
    code = main(["grad", case, "--wrt", ",".join(MODES_WRT), "--loss", "default", *sets])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["mode"] == "forward"  # auto: forward for 3 numbers
    np.testing.assert_allclose(out["loss"], float(value), rtol=1e-12)
    assert set(out["grad"]) == set(MODES_WRT)
    for k in MODES_WRT:
        np.testing.assert_allclose(out["grad"][k], float(grads[k]), rtol=1e-12)


@pytest.mark.slow
def test_sensitivities_match_scaling_laws():
    """Peak tendon force scales with the pre-tension (elasticity 1), effort with its
    square (elasticity 2): an independent check of the reverse-mode sensitivities."""
    rows, _ = sensitivities(jp.load_config(config_path("flexion")))
    row = next(r for r in rows if r["parameter"] == "controller.pretension")
    assert row["elasticity_peak_force"] == pytest.approx(1.0, rel=0.02)
    assert row["elasticity_effort"] == pytest.approx(2.0, rel=0.02)
