"""One validation path: every value that reaches the model (TOML, --set, --grid,
`jaxphal.sweep`, `set_param`) gets the schema's per-value check and the bounds that keep
a run honest and finite, each refused with a one-line message naming the key."""

import math

import jax
import numpy as np
import pytest

import jaxphal as jp
from conftest import one_line_error as _one_line
from jaxphal._cli import main
from jaxphal._config import ConfigError

# A tiny config: nothing here may compile, and a refusal must not need to.
TINY = {"sim.t_end": 1.0}
KNOTS = {"command.offsets": [[0.0, 0.0, 0.0]] * 2}


# The shipped insertions: on the surface, r / sqrt(2) off the axis in x and z.
_A = 0.005 / math.sqrt(2)
_INSERTIONS = [[sx * _A, 0.01, sz * _A] for sx, sz in ((-1, -1), (-1, 1), (1, -1), (1, 1))]


def _tiny(**overrides):
    return jp.load_config("flexion_fast", {**TINY, **overrides})


# ------------------------------------------------------------------ the new bounds
BAD = [
    ({"solver.rtol": 10.0}, "solver.rtol: must be <= 0.01 (looser gives wrong results"),
    ({"solver.rtol": 0.011}, "solver.rtol: must be <= 0.01"),
    ({"solver.atol": 1.0}, "solver.atol: must be <= 0.001 (looser gives wrong results"),
    ({"solver.max_steps": 1_000_001}, "solver.max_steps: must be <= 1000000 (a ceiling"),
    (
        {"sim.t_end": 6e6, "sim.save_dt": 0.01},
        "sim.save_dt: 6.0e+08 saved samples would take ~960 GB (limit 2 GiB); "
        "raise save_dt or lower t_end",
    ),
    ({"trajectory.amplitude": 2.0}, "trajectory.amplitude: must be within +-pi/2 rad"),
    ({"trajectory.amplitude": -1.6}, "trajectory.amplitude: must be within +-pi/2 rad"),
    ({"controller.pretension": 0.0}, "controller.pretension: must be > 0, got 0.0"),
    (
        {**KNOTS, "trajectory.t_start": 1.0},
        "trajectory.t_start: must be < sim.t_end = 1.0 when command.offsets has knots",
    ),
    ({**KNOTS, "trajectory.t_start": 3.0}, "trajectory.t_start: must be < sim.t_end"),
    (
        {"solver.name": "rodas4"},  # flexion_fast sets root_finder = "chord"
        "solver.root_finder: 'chord' does nothing with solver.name = 'rodas4' (no stage solves)",
    ),
    ({"solver.name": "tsit5"}, "solver.root_finder: 'chord' does nothing with solver.name"),
    (
        {"mtu.insertions": [[1.0, 0.01, 0.0]] + _INSERTIONS[1:]},  # 1 m off the bone
        "mtu.insertions[0]: [1.0, 0.01, 0.0] is off the phalange (need 0 <= y <= length",
    ),
    ({"mtu.insertions": [[0.0, 0.041, 0.0]] + _INSERTIONS[1:]}, "mtu.insertions[0]: "),
    ({"mtu.insertions": [[0.0, -0.001, 0.0]] + _INSERTIONS[1:]}, "mtu.insertions[0]: "),
    (  # a joint path's knot (one [x, y, z] per joint) on a tip path
        {"command.offsets": [[[0.0, 0.0, 0.0]]]},
        "command.offsets[0]: expected the tip's [x, y, z] for trajectory.kind = 'flexion'",
    ),
    ({"controller.rd": [5.0, 5.0, 5.0]}, "controller.rd: 3 values for 4 MTUs (mtu.insertions)"),
]


@pytest.mark.parametrize("overrides, message", BAD)
def test_bound_is_refused_with_one_line(overrides, message):
    with pytest.raises(ConfigError) as e:
        _tiny(**overrides)
    assert message in str(e.value)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize(
    "overrides",
    [
        {"solver.rtol": 1e-2, "solver.atol": 1e-3},
        {"solver.max_steps": 1_000_000},
        {"trajectory.amplitude": math.pi / 2},
        {"trajectory.amplitude": -math.pi / 2},
        {"sim.t_end": 1e4, "sim.save_dt": 0.01},  # 1e6 samples, ~1.6 GB
        {**KNOTS, "trajectory.t_start": 0.5},
        {"trajectory.t_start": 3.0},  # no knots: t_start past t_end is a plain hold
        {"solver.name": "rodas4", "solver.root_finder": "newton"},
        {"solver.name": "auto", "solver.root_finder": "chord"},  # chord for the gradients
        {"mtu.insertions": [[0.0, 0.04, 0.005]] + _INSERTIONS[1:]},  # the tip's rim
        {"mtu.insertions": [[0.0, 0.0, 0.0]] + _INSERTIONS[1:]},  # the base, on the axis
    ],
)
def test_values_at_the_bounds_are_accepted(overrides):
    _tiny(**overrides)


def test_shipped_cases_pass_every_check():
    for case in jp.case_names():
        jp.load_config(case)


@pytest.mark.parametrize(
    "override, message",
    [
        ("solver.rtol=10", "solver.rtol: must be <= 0.01"),
        ("solver.max_steps=2000000", "solver.max_steps: must be <= 1000000"),
        ("trajectory.amplitude=2.0", "trajectory.amplitude: must be within +-pi/2 rad"),
        ("controller.pretension=0", "controller.pretension: must be > 0, got 0.0"),
    ],
)
def test_bound_via_set_is_one_line(capsys, tmp_path, override, message):
    out = tmp_path / "o"
    code = main(["simulate", "flexion_fast", "--set", override, "--out", str(out), "-q"])
    assert code == 2
    _one_line(capsys.readouterr().err, message)
    assert not out.exists()


# ------------------------------------------------------------------ tune --knots
@pytest.mark.parametrize(
    "extra, message",
    [
        (["--knots", "-1"], "--knots: must be >= 0, got -1"),
        (
            ["--knots", "2", "--set", "trajectory.t_start=4.0"],
            "trajectory.t_start: must be < sim.t_end = 4.0 when command.offsets has knots",
        ),
    ],
)
def test_tune_knots_are_checked(capsys, tmp_path, extra, message):
    out = tmp_path / "o"
    argv = ["tune", "flexion_fast", "--wrt", "command.offsets", "--steps", "1"]
    code = main([*argv, "--out", str(out), "-q", *extra])
    assert code == 2
    _one_line(capsys.readouterr().err, message)
    assert not out.exists()


# ------------------------------------------------------------------ overrides from Python
def test_mapping_overrides_are_validated():
    with pytest.raises(ConfigError, match=r"^mtu\.kse: must be > 0, got -100000\.0$"):
        jp.load_config("flexion_fast", {"mtu.kse": -1e5})


# ------------------------------------------------------------------ set_param
SET_BAD = [
    ("mtu.kse", -1e5, "mtu.kse: must be > 0, got -100000.0"),
    ("phalange.mass", 0.0, "phalange.mass: must be > 0, got 0.0"),
    ("mtu.rde", 0, "mtu.rde: must be > 0, got 0.0"),
    ("trajectory.rise", 0.0, "trajectory.rise: must be > 0, got 0.0"),
    ("trajectory.amplitude", 3.0, "trajectory.amplitude: must be within +-pi/2 rad"),
    ("controller.pretension", 0.0, "controller.pretension: must be > 0, got 0.0"),
    ("controller.kp", float("nan"), "controller.kp: must be finite, got nan"),
    ("joint.kr[0]", -1.0, "joint.kr[0]: must be >= 0, got -1.0"),  # the leaf's spec
    ("joint.kr", [1.0, -2.0, 0.0], "joint.kr[1]: must be >= 0, got -2.0"),
    ("mtu.insertions[1,2]", np.inf, "mtu.insertions[1,2]: must be finite, got inf"),
    ("controller.kp", "fast", "controller.kp: expected a number"),
    ("controller.kp[2]", 1.0, "controller.kp[2]: controller.kp is one value for every MTU"),
    ("trajectory.rpm", 10.0, "trajectory.rpm: not used by trajectory.kind = 'flexion'"),
    ("drive.kr[0]", 1.0, "drive.kr[0]: not used by trajectory.kind = 'flexion'"),
]


@pytest.mark.parametrize("path, value, message", SET_BAD)
def test_set_param_refuses_bad_concrete_value(path, value, message):
    params = _tiny().params
    with pytest.raises(ConfigError) as e:
        jp.set_param(params, path, value)
    assert str(e.value).startswith(message), str(e.value)


def test_set_param_accepts_good_values_and_tracers():
    params = _tiny().params
    assert float(jp.set_param(params, "mtu.kse", 2e5).mtu.kse) == 2e5
    assert float(jp.set_param(params, "joint.kr[2]", 0.0).joint.kr[2]) == 0.0
    assert float(jp.set_param(params, "trajectory.amplitude", -1.0).path.amplitude) == -1.0
    # Under jit the value is a tracer: it cannot be checked and is set as given.
    kse = jax.jit(lambda v: jp.set_param(params, "mtu.kse", v).mtu.kse)(-1e5)
    assert float(kse) == -1e5


# ------------------------------------------------------------------ sweeps
GRID_BAD = [
    ({"mtu.kse": [1.6e5, 0.0, -1e5]}, "mtu.kse: must be > 0, got 0.0"),
    ({"mtu.kse": [-1e5]}, "mtu.kse: must be > 0, got -100000.0"),
    ({"phalange.mass": [0.0]}, "phalange.mass: must be > 0, got 0.0"),
    ({"mtu.rde": [1.0, 0.0]}, "mtu.rde: must be > 0, got 0.0"),
    ({"trajectory.rise": [0.0]}, "trajectory.rise: must be > 0, got 0.0"),
    ({"joint.kr[0]": [-1.0]}, "joint.kr[0]: must be >= 0, got -1.0"),
    ({"trajectory.amplitude": [0.5, 2.0]}, "trajectory.amplitude: must be within +-pi/2"),
    ({"controller.kp": [1.0], "controller.pretension": [0.0]}, "controller.pretension"),
    ({"mtu.insertions[0,0]": [0.0, 1.0]}, "mtu.insertions[0]: [1.0, 0.01, "),  # 1 m off
    ({"trajectory.radius": [0.01]}, "trajectory.radius: not used by trajectory.kind = 'flexion'"),
]


@pytest.mark.parametrize("grid, message", GRID_BAD)
def test_sweep_refuses_bad_grid_value_before_compiling(grid, message, tmp_path, no_compile):
    config = _tiny()
    out = tmp_path / "o"
    with pytest.raises(ConfigError) as e:
        jp.sweep(config, {k: np.array(v) for k, v in grid.items()}, out=out)
    assert str(e.value).startswith(message), str(e.value)
    assert not out.exists()


def test_sweep_applies_the_cross_checks(tmp_path):
    config = _tiny(**KNOTS, **{"trajectory.t_start": 0.5})
    out = tmp_path / "o"
    with pytest.raises(ConfigError, match=r"^trajectory\.t_start: must be < sim\.t_end = 1\.0"):
        jp.sweep(config, {"trajectory.t_start": np.array([0.2, 1.0])}, out=out)
    assert not out.exists()


@pytest.mark.parametrize(
    "spec, message",
    [
        ("mtu.kse=0,-1e5", "mtu.kse: must be > 0, got 0.0"),
        ("mtu.kse=-1e5", "mtu.kse: must be > 0, got -100000.0"),
        ("phalange.mass=0", "phalange.mass: must be > 0, got 0.0"),
        ("mtu.rde=0", "mtu.rde: must be > 0, got 0.0"),
        ("trajectory.rise=0:1:3", "trajectory.rise: must be > 0, got 0.0"),
        ("joint.kr[1]=-1,1", "joint.kr[1]: must be >= 0, got -1.0"),
    ],
)
def test_sweep_cli_refuses_bad_grid_value_before_compiling(
    capsys, tmp_path, no_compile, spec, message
):
    out = tmp_path / "o"
    argv = ["sweep", "flexion_fast", "--set", "sim.t_end=1.0", "--grid", spec]
    code = main([*argv, "--out", str(out), "-q", "--no-figures"])
    assert code == 2
    _one_line(capsys.readouterr().err, message)
    assert not out.exists()


def test_sweep_cli_checks_a_per_mtu_gain_before_compiling(capsys, tmp_path, no_compile):
    """With --per-mtu a grid may index one MTU's gain, and its values get the gain's check."""
    out = tmp_path / "o"
    argv = ["sweep", "flexion_fast", "--set", "sim.t_end=1.0", "--per-mtu"]
    code = main([*argv, "--grid", "controller.kp[2]=-1,1", "--out", str(out), "-q"])
    assert code == 2
    _one_line(capsys.readouterr().err, "controller.kp[2]: must be >= 0, got -1.0")
    assert not out.exists()
