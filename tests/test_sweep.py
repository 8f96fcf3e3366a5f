"""Parameter sweeps: rows equal single solves, device count does not change a number,
failures stay isolated, interrupted sweeps resume, bad grid specs get one-line errors."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxphal
from jaxphal import _metrics, _sweep
from jaxphal._config import ConfigError, set_param
from jaxphal._sweep import parse_grid, sweep

ROOT = Path(__file__).resolve().parent.parent
# The 4 s flexion of the trajectory-optimisation example at tight tolerances, and a step
# budget that the swept members need ~25% of, while K_P = 3e4 N/m (the MTCs chatter on
# the tension-only kink) cannot finish in it.
FAST = ["sim.energy=false", "solver.rtol=1e-9", "solver.atol=1e-12", "solver.max_steps=4000"]
# A vmapped member and its own solve round differently in batched LAPACK calls and fused
# kernels, so their adaptive step sequences differ slightly (e.g. 824 vs 842 steps): the
# rows agree to the accuracy of two rtol-1e-9 solutions (measured: <= 3e-7 relative).
ROW_RTOL = 1e-6


@pytest.fixture(scope="module")
def config():
    return jaxphal.load_config(ROOT / "configs" / "flexion_fast.toml", FAST)


GRID = {"controller.kp": np.array([300.0, 3000.0]), "mtu.kse": np.array([1.6e5, 4e5])}


@pytest.fixture(scope="module")
def table(config):
    return sweep(config, GRID, chunk=2).table


def test_default_chunks_batch_the_phalange_and_loop_over_a_chain():
    """On CPU a sweep vmaps the phalange's members all at once (per device) and runs a
    chain's one at a time, where a vmapped solve costs more per member than one of its own
    (docs/performance.md); a given chunk is kept."""
    cpu = jax.devices("cpu")
    phalange, finger = (jaxphal.load_config(c) for c in ("flexion_fast", "finger"))
    assert _sweep.chunk_per_device(phalange, 256, cpu[:1]) == 256
    assert _sweep.chunk_per_device(phalange, 255, cpu[:1] * 2) == 128
    assert _sweep.chunk_per_device(finger, 256, cpu[:1]) == 1
    assert _sweep.chunk_per_device(finger, 256, cpu[:1], chunk=8) == 8


def test_rows_equal_single_solves(config, table):
    assert list(table["status"]) == ["ok"] * 4
    for i in range(4):
        p = config.params
        for path in GRID:
            p = set_param(p, path, table[path][i])
        traj = jaxphal.solve(p, config.options)
        for name, fn in (
            ("tracking_mse_mm2", _metrics.tracking_mse_mm2),
            ("tip_max_mm", _metrics.tip_max_mm),
            ("effort", _metrics.effort),
        ):
            np.testing.assert_allclose(table[name][i], float(fn(traj)), rtol=ROW_RTOL)
        np.testing.assert_allclose(
            [table[f"f_se_peak_{k}"][i] for k in range(1, 5)],
            np.asarray(_metrics.peak_force(traj)),
            rtol=ROW_RTOL,
        )


def test_factorial_and_zip_order():
    m = _sweep.members({"a": np.array([1.0, 2.0]), "b": np.array([10.0, 20.0, 30.0])})
    np.testing.assert_array_equal(m["a"], [1, 1, 1, 2, 2, 2])
    np.testing.assert_array_equal(m["b"], [10, 20, 30, 10, 20, 30])
    z = _sweep.members({"a": np.array([1.0, 2.0]), "b": np.array([10.0, 20.0])}, zipped=True)
    np.testing.assert_array_equal(z["b"], [10, 20])


def test_failing_member_is_isolated(config):
    grid = {"controller.kp": np.array([300.0, 3e4]), "mtu.kse": np.array([1.6e5])}
    t = sweep(config, grid, chunk=2).table
    assert t["status"][0] == "ok"
    assert t["status"][1] == "max_steps_reached"
    assert t["steps"][1] == 4000
    assert np.isfinite(t["tracking_mse_mm2"][0])


def test_resume_after_interruption(config, table, tmp_path, monkeypatch):
    calls = {"n": 0}
    run_chunk = _sweep._run_chunk

    def interrupted(*args):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return run_chunk(*args)

    monkeypatch.setattr(_sweep, "_run_chunk", interrupted)
    with pytest.raises(KeyboardInterrupt):
        sweep(config, GRID, chunk=2, out=tmp_path)
    assert sorted(p.name for p in (tmp_path / "chunks").iterdir()) == ["chunk_00000.npz"]
    monkeypatch.setattr(_sweep, "_run_chunk", run_chunk)
    resumed = sweep(config, GRID, chunk=2, out=tmp_path, resume=True)
    assert resumed.summary["computed_members"] == 2  # the first chunk was not redone
    for name, col in table.items():
        np.testing.assert_array_equal(resumed.table[name], col)
    csv = (tmp_path / "results.csv").read_text().splitlines()
    assert csv[0].startswith("controller.kp,mtu.kse,") and csv[0].endswith(",status")
    assert len(csv) == 5
    with pytest.raises(ConfigError, match="different sweep"):
        sweep(config, {"controller.kp": np.array([1.0])}, chunk=2, out=tmp_path, resume=True)
    with pytest.raises(ConfigError, match="--resume"):
        sweep(config, GRID, chunk=2, out=tmp_path)


_SUBPROCESS = """
import json, os, sys, numpy as np, jax
if "RANK" in os.environ:  # one of several processes, as on several hosts
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(os.environ["COORDINATOR"], int(os.environ["NPROC"]),
                               int(os.environ["RANK"]))
import jaxphal
from jaxphal._sweep import sweep
assert len(jax.devices()) == int(os.environ["NDEV"]), jax.devices()
cfg = jaxphal.load_config(sys.argv[1], sys.argv[2:])
t = sweep(cfg, %r, chunk=1).table
print(json.dumps({k: [str(x) for x in v] if k == "status" else v.tolist() for k, v in t.items()}))
""" % {k: v.tolist() for k, v in GRID.items()}


def _tables(envs: list[dict]) -> list[dict]:
    """The sweep table printed by `_SUBPROCESS` in each of len(envs) processes run at once."""
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _SUBPROCESS, str(ROOT / "configs" / "flexion_fast.toml"), *FAST],
            env=dict(os.environ, JAX_PLATFORMS="cpu", **e),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for e in envs
    ]
    try:
        outs = [p.communicate(timeout=600) for p in procs]
    finally:  # a process waiting for a peer that failed would otherwise stay behind
        for p in procs:
            p.kill()
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-2000:]
    return [json.loads(out.splitlines()[-1]) for out, _ in outs]


def _assert_same_table(printed: dict, table: dict):
    for name, col in table.items():
        expected = [str(x) for x in col] if name == "status" else col.tolist()
        assert printed[name] == expected, name


@pytest.mark.slow  # ~2 min: four compiles in a subprocess
def test_four_devices_equal_one(config):
    """Split over 4 (virtual CPU) devices, one member each, vs one device, one member
    per call: the same numbers, bit for bit."""
    (four,) = _tables([{"XLA_FLAGS": "--xla_force_host_platform_device_count=4", "NDEV": "4"}])
    _assert_same_table(four, sweep(config, GRID, chunk=1).table)


@pytest.mark.slow  # ~1 min: two processes compiling at once
def test_two_processes_equal_one(config):
    """Two processes joined by `jax.distributed.initialize` (the multi-host recipe, on
    localhost with CPU collectives), one device each: both print the whole table, and it
    equals the one-process table bit for bit."""
    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        port = sock.getsockname()[1]
    common = {"COORDINATOR": f"localhost:{port}", "NPROC": "2", "NDEV": "2", "XLA_FLAGS": ""}
    tables = _tables([dict(common, RANK=str(rank)) for rank in range(2)])
    one = sweep(config, GRID, chunk=1).table
    for printed in tables:
        _assert_same_table(printed, one)


@pytest.mark.parametrize(
    "spec, message",
    [
        ("controller.kp", "expected path=start:stop:count"),
        ("controller.kp=1:2:0", "empty range"),
        ("controller.kp=1:2:x", "not start:stop:count"),
        ("controller.kp=a,b", "not start:stop:count"),
        ("controller.kp=0:10:5:log", "log spacing"),
        ("controller.kp=1:nan:3", "finite"),
    ],
)
def test_bad_grid_specs(spec, message):
    with pytest.raises(ConfigError, match=message):
        parse_grid(spec)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--grid", "controller.nope=1,2"], "controller.nope"),
        (["--grid", "trajectory.kind=1,2"], "trajectory.kind"),
        (["--grid", "joint.kr=1,2"], "joint.kr has shape"),
        (["--grid", "joint.kr[5]=1,2"], "joint.kr has shape"),
        (["--grid", "controller.kp=1:2:0"], "empty range"),
        (["--grid", "controller.kp=1,2", "--grid", "controller.kp=3"], "twice"),
        (["--grid", "controller.kp=1,2", "--grid", "controller.rd=3", "--zip"], "same number"),
        (["--grid", "controller.kp=1,2", "--chunk", "0"], "--chunk: must be >= 1"),
        (["--grid", "controller.kp=1,2", "--cpu-devices", "0"], "--cpu-devices: must be >= 1"),
    ],
)
def test_sweep_cli_errors_are_one_line(args, message, tmp_path):
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "jaxphal",
            "sweep",
            str(ROOT / "configs" / "flexion_fast.toml"),
            "--out",
            str(tmp_path / "o"),
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], run.stderr
    assert not (tmp_path / "o").exists()


def test_sweep_cli_writes_results_summary_and_heatmap(table, tmp_path):
    """The CLI on two CPU devices (`--cpu-devices 2`, LU member by member) writes the
    1-device table (same members per device and call), bit for bit, and its files."""
    out = tmp_path / "s"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "jaxphal",
            "sweep",
            str(ROOT / "configs" / "flexion_fast.toml"),
            *sum((["--set", s] for s in FAST), []),
            "--grid",
            "controller.kp=300,3000",
            "--grid",
            "mtu.kse=1.6e5,4e5",
            "--chunk",
            "2",
            "--cpu-devices",
            "2",
            "--out",
            str(out),
            "-q",
        ],
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["members"] == 4 and summary["failures"] == 0 and len(summary["devices"]) == 2
    assert summary["sims_per_s"] > 0 and summary["peak_memory_mb"] > 0
    assert summary["figures"] == ["sweep_heatmap.png"] and (out / "sweep_heatmap.png").exists()
    lines = (out / "results.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[:2] == ["controller.kp", "mtu.kse"] and header[-1] == "status"
    assert {
        "tracking_mse_mm2",
        "tracking_rms_mm",
        "tip_max_mm",
        "effort",
        "steps",
        "f_se_peak_1",
        "f_se_min_4",
    } <= set(header)
    assert header == list(table)
    for name, col in zip(header, zip(*(line.split(",") for line in lines[1:]))):
        expected = table[name]
        assert list(col) == (
            [str(x) for x in expected]
            if name in ("status", "steps")
            else [repr(float(x)) for x in expected]
        ), name


@pytest.mark.parametrize("transpose", [False, True])
def test_lu_matches_lineax(transpose):
    """jaxphal's LU (permutation formed once) solves like lineax's LU, bit for bit, for
    A x = b and A^T x = b (the transposed solves of reverse mode); the sweeps' variants
    (solves vectorised across the batch, the LU also member by member) agree to rounding
    and with each other bit for bit; and A x = b holds."""
    import lineax as lx

    from jaxphal._linalg import LU

    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 9, 9))  # no diagonal dominance: the LU pivots
    b = rng.normal(size=(5, 9))

    def solve_with(solver):
        def one(a, b):
            op = lx.MatrixLinearOperator(a)
            return lx.linear_solve(op.T if transpose else op, b, solver).value

        return np.asarray(jax.vmap(one)(a, b))

    x = solve_with(LU())
    np.testing.assert_array_equal(x, solve_with(lx.LU()))
    cpu = solve_with(LU(batching="cpu"))
    np.testing.assert_allclose(cpu, x, rtol=1e-13, atol=1e-15)
    np.testing.assert_array_equal(solve_with(LU(batching="cpu-memberwise")), cpu)
    lhs = np.einsum("nji,nj->ni" if transpose else "nij,nj->ni", a, x)
    np.testing.assert_allclose(lhs, b, rtol=0, atol=1e-12)


@pytest.mark.slow  # CI time (~60 s); the sweep's rows and its CLI stay in CI
def test_slow_members_are_rerun_with_the_full_budget():
    """At the default tolerances flexion_fast needs ~340 steps at K_P = 300 N/m and ~64,000
    at 1e4 (the MTCs chatter): with max_steps = 8000 the first pass gives each member
    2000 steps, the fast one finishes there, the slow one is re-run alone with all 8000
    (and still does not finish)."""
    config = jaxphal.load_config(
        ROOT / "configs" / "flexion_fast.toml", ["sim.energy=false", "solver.max_steps=8000"]
    )
    r = sweep(config, {"controller.kp": np.array([300.0, 1e4])})
    assert r.summary["first_pass_steps"] == 2000 and r.summary["rerun_members"] == 1
    assert list(r.table["status"]) == ["ok", "max_steps_reached"]
    assert r.table["steps"][0] < 2000 and r.table["steps"][1] == 8000


def test_budget_keeps_the_finished_members(config, table, tmp_path, monkeypatch):
    """A budget spent during the first chunk (each chunk made to take 2 s): that chunk's
    members are kept, the rest are `not_run` (NaN metrics), and --resume completes the
    sweep to the full table."""
    run_chunk = _sweep._run_chunk

    def slow(*args):
        out = run_chunk(*args)
        time.sleep(2.0)
        return out

    monkeypatch.setattr(_sweep, "_run_chunk", slow)
    stopped = sweep(config, GRID, chunk=2, out=tmp_path, budget_s=1.0)
    assert list(stopped.table["status"]) == ["ok", "ok", "not_run", "not_run"]
    assert stopped.summary["not_run"] == 2 and stopped.summary["failures"] == 0
    assert np.isnan(stopped.table["tracking_mse_mm2"][2:]).all()
    for name, col in table.items():
        np.testing.assert_array_equal(stopped.table[name][:2], col[:2])
    monkeypatch.setattr(_sweep, "_run_chunk", run_chunk)
    resumed = sweep(config, GRID, chunk=2, out=tmp_path, resume=True)
    assert resumed.summary["computed_members"] == 2
    for name, col in table.items():
        np.testing.assert_array_equal(resumed.table[name], col)


@pytest.mark.slow  # ~1 min: two sweep compiles
@pytest.mark.parametrize("case", ["flexion", "adduction"])
def test_gain_range_solvable(case):
    """The whole documented gain range (`jaxphal bench --only gains`): every member of the
    K_P x R_D grid finishes ok at the default tolerances, at most 1.1x the steps of the
    paper's gains."""
    from jaxphal.bench import GAIN_GRID

    config = jaxphal.load_config(case, ["sim.energy=false"])
    paper = int(jaxphal.simulate(config).stats.num_steps)
    grid = {k: np.geomspace(*v) for k, v in GAIN_GRID.items()}
    table = sweep(config, grid).table
    assert (table["status"] == "ok").all(), table["status"]
    assert table["steps"].max() <= 1.1 * paper, (table["steps"].max(), paper)


@pytest.mark.slow  # ~30 s: the reference to t = 12 s
def test_circumduction_rattle_at_stiff_gains_is_the_models():
    """Why part of circumduction's gain range costs 100x the paper's gains: with K_P = 1e3
    N/m and R_D = 1 N s/m the MTCs, the only stiffness and damping of the joint's free
    axes, ring at ~45 Hz once the motion starts (then tendons go slack and taut thousands
    of times). The independent reference rings the same way: amplitude of q_SE,1 within 10%
    over each 0.1 s window from 10.5 to 12 s, so the steps go to the model's own motion."""
    import reference
    from conftest import config_path

    overrides = {"controller.kp": 1000.0, "controller.rd": 1.0, "sim.t_end": 12.0}
    overrides["sim.save_dt"] = 0.0025
    ours = jaxphal.simulate(jaxphal.load_config("circumduction", overrides))
    ref = reference.simulate(
        reference.load(config_path("circumduction"), overrides), 1e-9, 1e-12, "LSODA"
    )
    t, q = ref["t"], ref["q_se"][:, 0]
    ring = []
    for end in (10.5, 11.0, 11.5, 12.0):
        w = (t > end - 0.1) & (t <= end + 1e-9)
        ring.append(np.ptp(q[w]) / 2)
        np.testing.assert_allclose(np.ptp(np.asarray(ours.q_se)[w, 0]) / 2, ring[-1], rtol=0.1)
    assert ring[0] > 1e-9 and ring[0] > 5 * ring[-1]  # a nm-scale ringing that decays
