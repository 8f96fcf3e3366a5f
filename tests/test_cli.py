"""CLI and config validation: clear one-line errors, atomic outputs, the documented files."""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest

import jaxphal as jp
from conftest import config_path
from conftest import one_line_error as _one_line_error
from jaxphal._cli import main

FLEX = str(config_path("flexion"))
FLEX_TEXT = config_path("flexion").read_text()


def _run(capsys, *argv):
    code = main(list(argv))
    err = capsys.readouterr().err
    return code, err


BAD_SETS = [
    ("controller.kq=1", "controller.kq"),  # unknown key
    ("control.kp=1", "control.kp"),  # unknown section
    ('controller.kp="fast"', "controller.kp"),  # wrong type
    ("controller.kp=true", "controller.kp"),
    ("controller.kp=inf", "controller.kp"),  # non-finite
    ("controller.kp=nan", "controller.kp"),
    ("controller.kp=-1.0", "controller.kp"),
    ("phalange.mass=0.0", "phalange.mass"),  # non-positive mass, length, stiffness
    ("phalange.length=-0.04", "phalange.length"),
    ("mtu.kse=0", "mtu.kse"),
    ("mtu.free_mass=0", "mtu.free_mass"),
    ("joint.kt=[1e5, -1.0, 1e5]", "joint.kt[1]"),
    ("solver.rtol=0", "solver.rtol"),  # tolerances
    ("solver.atol=-1e-9", "solver.atol"),
    ("solver.max_steps=1.5", "solver.max_steps"),
    ('solver.name="euler"', "solver.name"),
    ("joint.kr=[100.0, 100.0]", "joint.kr"),  # wrong number of coordinates
    ("mtu.insertions=[[0.0, 0.01]]", "mtu.insertions[0]"),
    ("mtu.origins=[[0.0, 0.0, 0.0]]", "mtu.origins"),  # count mismatch
    ("mtu.insertions=[]", "mtu.insertions"),
    ('trajectory.kind="wiggle"', "trajectory.kind"),
    ("trajectory.radius=0.01", "trajectory.radius"),  # not used by flexion
    ("trajectory.rise=0", "trajectory.rise"),
    ("sim.save_dt=0.7", "sim.save_dt"),  # does not divide t_end
    ("sim.t_end=0", "sim.t_end"),
    ("controller", "--set"),  # malformed override
]


@pytest.mark.parametrize("override, key", BAD_SETS)
def test_bad_value_gets_one_line_error(capsys, tmp_path, override, key):
    out = tmp_path / "out"
    code, err = _run(capsys, "simulate", FLEX, "--out", str(out), "--set", override, "-q")
    assert code == 2
    _one_line_error(err, key)
    assert not out.exists()


def test_origin_at_insertion_is_rejected(capsys, tmp_path):
    ins = "[[0.001, 0.0, 0.001], [0.0, 0.01, 0.005]]"
    org = "[[0.001, 0.0, 0.001], [0.0, 0.0, 0.02]]"
    code, err = _run(
        capsys,
        "simulate",
        FLEX,
        "--set",
        f"mtu.insertions={ins}",
        "--set",
        f"mtu.origins={org}",
        "--out",
        str(tmp_path / "o"),
        "-q",
    )
    assert code == 2
    _one_line_error(err, "mtu.origins[0]")


@pytest.mark.parametrize(
    "text, key",
    [
        ("[phalange]\nlength = 0.04\n[nonsense]\nx = 1\n", "nonsense"),
        ("[phalange\nlength = 0.04\n", "invalid TOML"),
        (FLEX_TEXT.replace("kp = 6700.0", "kpp = 6700.0"), "controller.kpp"),
        (FLEX_TEXT.replace("rd = 20.0", ""), "controller.rd"),  # missing
    ],
)
def test_bad_file_gets_one_line_error(capsys, tmp_path, text, key):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    code, err = _run(capsys, "simulate", str(cfg), "--out", str(tmp_path / "o"), "-q")
    assert code == 2
    _one_line_error(err, key)


def test_missing_config_file(capsys, tmp_path):
    code, err = _run(capsys, "simulate", str(tmp_path / "nope.toml"), "-q")
    assert code == 2
    _one_line_error(err, "nope.toml")


def test_failed_solve_leaves_no_output(capsys, tmp_path):
    out = tmp_path / "out"
    code, err = _run(
        capsys, "simulate", FLEX, "--set", "solver.max_steps=20", "--out", str(out), "-q"
    )
    assert code == 1
    _one_line_error(err, "maximum number of solver steps")
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_failed_solve_raises_not_nan():
    cfg = jp.load_config(FLEX, {"solver.max_steps": 20})
    with pytest.raises(jp.SimulationError, match="maximum number of solver steps"):
        jp.simulate(cfg)
    traj = jp.simulate(cfg, throw=False)
    assert jp.RESULTS.max_steps_reached == traj.stats.result
    assert not np.isnan(np.asarray(traj.real_com)).any()  # unreached samples are inf, flagged


# flexion_fast at K_P = 1e4 N/m needs ~64,000 steps (its MTCs chatter): seconds of solving.
SLOW = ["--set", "controller.kp=10000.0", "--set", "solver.max_steps=100000"]


def test_budget_stops_a_long_solve_and_keeps_what_it_reached(capsys, tmp_path):
    """`--budget`: one-line message, exit 1, the trajectory up to the stop written, no
    figures; the API returns the same partial trajectory with the status 'budget'."""
    out = tmp_path / "out"
    code, err = _run(
        capsys, "simulate", "flexion_fast", *SLOW, "--budget", "0.3", "--out", str(out), "-q"
    )
    assert code == 1
    _one_line_error(err, "--budget: the 0.3 s wall-clock budget ran out at t = ")
    assert sorted(p.name for p in out.iterdir()) == ["summary.json", "trajectory.csv"]
    info = json.loads((out / "summary.json").read_text())
    assert info["status"] == "budget" and 0 < info["t_reached"] < 4.0
    rows = (out / "trajectory.csv").read_text().strip().splitlines()
    assert float(rows[-1].split(",")[0]) == pytest.approx(info["t_reached"])
    cfg = jp.load_config("flexion_fast", {"controller.kp": 1e4, "solver.max_steps": 100000})
    traj = jp.simulate(cfg, throw=False, budget_s=0.3)
    assert jp.status(traj.stats.result) == "budget"
    reached = np.isfinite(np.asarray(traj.real_tip)).all(axis=1)
    assert 1 < reached.sum() < len(reached) and reached[: reached.sum()].all()
    with pytest.raises(jp.SimulationError, match="its wall-clock budget ran out"):
        jp.simulate(cfg, budget_s=0.3)
    code, err = _run(capsys, "simulate", "flexion_fast", "--budget", "0", "-q")
    assert code == 2
    _one_line_error(err, "--budget: must be > 0 seconds, got 0")


def test_simulate_writes_documented_outputs(tmp_path):
    out = tmp_path / "flex"
    # (t_end as in test_rerun_leaves_no_stale_files: one compiled solve for both)
    assert main(["simulate", FLEX, "--out", str(out), "-q", "--set", "sim.t_end=2.0"]) == 0
    head = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    required = ["t"]
    for name in ("real_com", "virtual_com", "real_tip", "virtual_tip"):
        required += [f"{name}_{a}" for a in "xyz"]
    for name in ("q_se", "q_pe", "f_se", "f_pe", "f_cf", "eps"):
        required += [f"{name}_{i}" for i in range(1, 5)]
    assert head[: len(required)] == required
    data = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    assert data.shape[0] == 21 and np.allclose(data[:, 0], np.linspace(0, 2, 21))
    assert np.isfinite(data).all()
    summary = json.loads((out / "summary.json").read_text())
    for key in (
        "tracking_rms_mm",
        "tip_rms_mm",
        "f_se_peak_n",
        "f_se_min_n",
        "solver",
        "compile_s",
        "run_s",
        "versions",
        "energy_residual_relative",
    ):
        assert key in summary
    assert (
        summary["solver"]["steps"] == summary["solver"]["accepted"] + summary["solver"]["rejected"]
    )
    figures = {p.name for p in (out / "figures").iterdir()}
    assert {
        "desired_angle.png",
        "postures.png",
        "com.png",
        "mtc_se.png",
        "pe.png",
        "animation.gif",
    } <= figures
    assert not [p for p in tmp_path.rglob("*") if p.name.endswith(".tmp")]


def test_help_and_no_traceback_in_a_real_process(tmp_path):
    for argv in (["--help"], ["simulate", "--help"], ["bench", "--help"]):
        r = subprocess.run([sys.executable, "-m", "jaxphal", *argv], capture_output=True, text=True)
        assert r.returncode == 0 and "usage: jaxphal" in r.stdout
    r = subprocess.run(
        [sys.executable, "-m", "jaxphal", "simulate", FLEX, "--set", "mtu.kse=0"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and r.stderr.strip() == "jaxphal: error: mtu.kse: must be > 0, got 0.0"


@pytest.mark.parametrize(
    "argv, key",
    [
        (["bench", "--repeats", "0"], "--repeats: must be >= 1"),
        (["bench", "--only", "sweeep", "--cpu-devices", "0"], "--cpu-devices: must be >= 1"),
        # 1 device: this process's JAX may have started (with one) or not (then it gets one)
        (["bench", "--only", "sweeep", "--cpu-devices", "1"], "--only: unknown section 'sweeep'"),
        (["bench", "--peer-python", "/no/such/python"], "--peer-python: not an executable file"),
    ],
)
def test_bench_bad_options_get_one_line_errors(capsys, argv, key):
    code, err = _run(capsys, *argv)
    assert code == 2
    _one_line_error(err, key)


@pytest.mark.skipif(
    jax.default_backend() != "cpu",
    reason="op_times reads XLA:CPU's op names (a GPU trace names its kernels otherwise)",
)
def test_bench_profile_reports_time_by_kind_of_xla_op(tmp_path, capsys):
    """`--profile`: each section under XLA's profiler, then its compiled programs' ops
    by kind, counted as they ran (a toy section: three solves of one LU and two
    triangular solves each)."""
    import argparse

    import jax.numpy as jnp

    from jaxphal import bench
    from jaxphal._linalg import lu_factor, lu_solve

    solve = jax.jit(lambda a, b: lu_solve(lu_factor(a), b))
    a, b = jnp.eye(5) + 0.1 * jnp.arange(25.0).reshape(5, 5), jnp.ones(5)
    jax.block_until_ready(solve(a, b))

    def toy(args):
        return [float(solve(a, b)[0]) for _ in range(3)]

    args = argparse.Namespace(only="toy", json=None, profile=str(tmp_path))
    assert bench.main(args, {"toy": toy}) == 0
    times = bench.op_times(tmp_path / "toy")
    assert times["lu"][1] == 3 and times["triangular_solve"][1] == 6
    assert all(t >= 0 for t, _ in times.values())
    out = capsys.readouterr().out
    assert "== toy: time in compiled programs by kind of XLA op" in out
    assert any(line.split()[:1] == ["triangular_solve"] for line in out.splitlines())


def test_bench_env_ratios_against_the_peer_in_simulated_time(capsys):
    """The env section's ratios against MyoSuite (a made-up round of its script's JSON):
    simulated s per wall s, jaxphal's one env at its own and at MyoSuite's control
    interval against MyoSuite's one env, the batch against MyoSuite's faster vector env."""
    from jaxphal.envs import bench

    peer = {
        "dt": 0.02,
        "ready_s": 0.9,
        "versions": {"myosuite": "3.0.0"},
        "single": {"steps": 500, "seconds": 0.125},  # 80 sim s / wall s
        "sync": {"steps": 1280, "seconds": 0.4},  # 64
        "async": {"num_envs": 2, "steps": 1280, "seconds": 0.32},  # 80
    }
    ours = dict(zip(bench.LABELS, ({"sim_per_wall": v} for v in (20.0, 200.0, 400.0, 40.0))))
    ratios = bench._peer_rows([peer, {**peer, "single": {"steps": 500, "seconds": 0.25}}], ours)
    assert ratios["ratios"] == {"one env": 0.25, "one env, 20 ms control": 0.5, "batch": 5.0}
    assert "one env 0.25x at jaxphal's control interval, 0.50x at MyoSuite's 20 ms" in (
        capsys.readouterr().out
    )


def test_config_round_trip(tmp_path):
    for case in ("flexion", "adduction", "circumduction"):
        cfg = jp.load_config(config_path(case))
        (tmp_path / "c.toml").write_text(jp.dumps(cfg))
        again = jp.load_config(tmp_path / "c.toml")
        assert again.options == cfg.options
        for a, b in zip(
            *(np.asarray(x) for x in (cfg.params.mtu.insertions, again.params.mtu.insertions))
        ):
            assert np.array_equal(a, b)
        assert jp.to_dict(again) == jp.to_dict(cfg)


def test_cases_by_name_from_any_directory(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no configs/ here: the cases are package data
    assert main(["cases"]) == 0
    listed = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert (
        listed
        == jp.case_names()
        == [
            "adduction",
            "circumduction",
            "finger",
            "finger_circumduction",
            "finger_tap",
            "flexion",
            "flexion_fast",
        ]
    )
    assert jp.load_config("flexion").options == jp.load_config(FLEX).options
    code, err = _run(capsys, "simulate", "flexon", "-q")
    assert code == 2
    _one_line_error(err, "flexon: no such config file or case; cases: adduction, circumduction")


def test_rerun_leaves_no_stale_files(tmp_path):
    """A rerun with fewer outputs (no GIF, then no figures) removes what the earlier run
    wrote, and leaves files it does not own alone."""
    out = tmp_path / "out"
    argv = ["simulate", FLEX, "--out", str(out), "-q", "--set", "sim.t_end=2.0"]
    assert main(argv) == 0
    assert (out / "figures" / "animation.gif").exists()
    (out / "notes.txt").write_text("mine")
    assert main([*argv, "--no-gif"]) == 0
    assert (out / "figures" / "postures.png").exists()
    assert not (out / "figures" / "animation.gif").exists()
    assert main([*argv, "--no-figures"]) == 0
    assert sorted(p.name for p in out.rglob("*") if p.is_file()) == [
        "notes.txt",
        "summary.json",
        "trajectory.csv",
    ]


@pytest.mark.parametrize(
    "argv, key",
    [
        (["train", "--out", "x", "--eval-episodes", "-1"], "--eval-episodes: must be >= 0"),
        (["evaluate", "--env", "PhalangeTrack", "--curve", "c.png"], "--curve: needs --checkpoint"),
        (["simulate", FLEX, "--bogus"], "unrecognized arguments: --bogus"),
        (["train", "--out", "x", "--seed", "-1"], "--seed: must be in [0, 2**32), got -1"),
        (["evaluate", "--env", "PhalangeTrack", "--seed", "4294967296"], "--seed: must be in"),
        (["train", "--out", "x", "--steps", "100"], "--steps: must be >= --num-envs x --rollout"),
        (["grad", FLEX, "--wrt", "trajectory.rpm"], "trajectory.rpm: not used by trajectory.kind"),
        (["grad", FLEX, "--wrt", "drive.kr"], "drive.kr: not used by trajectory.kind = 'flexion'"),
        (
            ["grad", FLEX, "--wrt", "controller.kp", "--loss", "tracking_mse_mm2=nan"],
            "--loss: weight of tracking_mse_mm2 must be > 0 and finite, got 'nan'",
        ),
        (
            [
                "tune",
                FLEX,
                "--wrt",
                "controller.kp",
                "--steps",
                "1",
                "--out",
                "o",
                "--loss",
                "active_effort=-1",
            ],
            "--loss: weight of active_effort must be > 0 and finite, got '-1'",
        ),
    ],
)
def test_train_evaluate_and_parser_errors_are_one_line(capsys, tmp_path, monkeypatch, argv, key):
    monkeypatch.chdir(tmp_path)
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's own errors exit from the parser
        code = e.code
    assert code == 2
    _one_line_error(capsys.readouterr().err, key)
    assert list(tmp_path.iterdir()) == []
