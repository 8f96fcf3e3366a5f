"""Command line: `jaxphal simulate | grad | tune | ... | train | evaluate` (`jaxphal --help`).

The application layer: the one module that drives the core, `jaxphal.envs` and
`jaxphal.train` (each imported when its command runs). Bad input ends with one line on
stderr, `jaxphal: error: ...`, and exit status 2; a failed solve with exit status 1.
Outputs are staged and renamed into place, so a run that fails leaves no partial files,
and a rerun removes what an earlier run wrote and this one did not.
Compiled solves come from the cache (`jaxphal.cache`); commands run with
``EQX_ON_ERROR=nan`` unless it is set, so their solves hold no host callbacks and can be
cached (failures are reported through the solver's result code, never as silent NaNs).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

_T0 = time.perf_counter()  # when the command line started loading (see cmd_simulate)
EXIT_USAGE, EXIT_FAILED = 2, 1
# What `simulate` writes into its output directory (stale ones are removed on a rerun).
SIMULATE_OUTPUTS = ("trajectory.csv", "summary.json", "figures")


class CLIError(Exception):
    """A one-line message for the user; `code` is the exit status."""

    def __init__(self, message: str, code: int = EXIT_USAGE):
        super().__init__(message)
        self.code = code


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "config",
        metavar="CASE",
        help="a shipped case (`jaxphal cases`, e.g. flexion) or a TOML config file",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help='override one config value (TOML syntax: 2e4, [1, 2, 3], "kvaerno4"); repeatable',
    )


def _add_per_mtu_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--per-mtu",
        action="store_true",
        help="give controller.kp and controller.rd one value per MTU (a single value "
        "repeated), so that they are tuned, differentiated or swept MTU by MTU "
        "(e.g. controller.kp[2])",
    )


def _load(args, extra=()):
    """The config of CASE with its --set overrides and `extra` ones; with --per-mtu,
    its gains one per MTU (`jaxphal._config.per_mtu`)."""
    from ._config import load_config, per_mtu

    config = load_config(args.config, [*args.set, *extra])
    return per_mtu(config) if args.per_mtu else config


def use_cpu_devices(n: int | None) -> None:
    """Give JAX's CPU backend `n` devices; only before JAX has started. `n` None: one per
    usable core, unless JAX_NUM_CPU_DEVICES or XLA_FLAGS already set a count or JAX has
    started (then nothing changes). A CPU device runs a sweep's solver loop on one
    thread, so a sweep over N devices runs N loops at once (`jaxphal._sweep`); GPUs are
    unaffected."""
    import os

    import jax

    requested = n is not None
    if not requested:
        if "JAX_NUM_CPU_DEVICES" in os.environ or "host_platform_device_count" in os.environ.get(
            "XLA_FLAGS", ""
        ):
            return
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if n < 1:
        raise CLIError(f"--cpu-devices: must be >= 1, got {n}")
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # JAX ran before the command, e.g. `main` called from Python
        if requested and len(jax.devices("cpu")) != n:
            raise CLIError(
                f"--cpu-devices: JAX's CPU backend has already started with "
                f"{len(jax.devices('cpu'))} device(s)"
            ) from None


def trajectory_table(traj) -> tuple[list[str], list]:
    """Column names and rows of `trajectory.csv` (SI units, one row per saved time).
    Per-segment values of a chain are named `<name>_<segment>_<axis>` (segments
    numbered from 1); one segment keeps `<name>_<axis>`."""
    import numpy as np

    n = traj.q_se.shape[1]
    n_seg = traj.real_com.shape[1]
    cols: list[tuple[str, np.ndarray]] = [("t", traj.t)]

    def xyz(name, x):
        return [(f"{name}_{a}", x[:, k]) for k, a in enumerate("xyz")]

    def per_segment(name, x):
        if n_seg == 1:
            return xyz(name, x[:, 0])
        return [c for s in range(n_seg) for c in xyz(f"{name}_{s + 1}", x[:, s])]

    for name in ("real_com", "virtual_com"):
        cols += per_segment(name, getattr(traj, name))
    for name in ("real_tip", "virtual_tip"):
        cols += xyz(name, getattr(traj, name))
    if n_seg > 1:
        for name in ("real_segment_tip", "virtual_segment_tip"):
            cols += per_segment(name, getattr(traj, name))
    for name in ("q_se", "q_pe", "f_se", "f_pe", "f_cf", "eps", "f_de", "tendon_length"):
        cols += [(f"{name}_{i + 1}", getattr(traj, name)[:, i]) for i in range(n)]
    if traj.desired_angle.ndim == 1:
        cols.append(("desired_angle", traj.desired_angle))
    else:
        cols += per_segment(
            "desired_angle", np.broadcast_to(traj.desired_angle, traj.real_angle.shape)
        )
    if traj.desired_tip is not None:
        cols += xyz("desired_tip", traj.desired_tip)
    for name in ("real_angle", "virtual_angle"):
        cols += per_segment(name, getattr(traj, name))
    if traj.energy is not None:
        cols.append(("energy_residual", traj.energy.residual))
    return [c[0] for c in cols], np.column_stack([np.asarray(c[1]) for c in cols])


def _summary_values(traj) -> dict:
    """The metrics of `summary.json` (JAX), compiled as one cached program."""
    import jax.numpy as jnp

    from . import _metrics as m

    out = {
        "tracking_rms_mm": m.tracking_rms_mm(traj),
        "tracking_max_mm": m.tracking_max_mm(traj),
    }
    if traj.desired_tip is not None:
        out.update(tip_rms_mm=m.tip_rms_mm(traj), tip_max_mm=m.tip_max_mm(traj))
    else:
        out.update(angle_rms_deg=m.angle_rms_deg(traj), angle_max_deg=m.angle_max_deg(traj))
    out |= {
        "f_se_peak_n": m.peak_force(traj),
        "f_se_min_n": m.min_force(traj),
        "f_cf_peak_n": jnp.max(traj.f_cf, axis=0),
        "f_cf_min_n": jnp.min(traj.f_cf[1:], axis=0),
        "effort_n2": m.effort(traj),
    }
    if traj.energy is not None:
        out["energy_residual_max_j"] = jnp.max(jnp.abs(traj.energy.residual))
        out["energy_residual_relative"] = m.energy_residual(traj)
    return out


def summary(traj, config, timings: dict, case: str) -> dict:
    """`summary.json` of a simulated case (`case`: its name): errors, forces, solver
    steps, timings [s]."""
    import jax
    import numpy as np

    from . import cache
    from ._solve import resolved, status
    from .files import versions

    values = cache.compiled("summary", jax.jit(_summary_values), (traj,), static=config.options)(
        traj
    )
    values = {k: np.asarray(v).tolist() for k, v in values.items()}
    out = {
        "case": case,
        "kind": config.params.path.kind,
        "status": status(traj.stats.result),
        **values,
        "slack_mtus": [i + 1 for i, v in enumerate(values["f_se_min_n"]) if v <= 0.0],
        "solver": {
            "name": resolved(config.options, differentiated=False).solver,
            "steps": int(traj.stats.num_steps),
            "accepted": int(traj.stats.num_accepted),
            "rejected": int(traj.stats.num_rejected),
        },
        "compile_s": timings.get("trace", 0.0) + timings.get("compile", 0.0),
        "run_s": timings["solve"],
        "timings": timings,
        "versions": versions(),
    }
    order = [
        "case",
        "kind",
        "status",
        "tracking_rms_mm",
        "tracking_max_mm",
        "tip_rms_mm",
        "tip_max_mm",
        "angle_rms_deg",
        "angle_max_deg",
        "f_se_peak_n",
        "f_se_min_n",
        "f_cf_peak_n",
        "f_cf_min_n",
        "slack_mtus",
        "effort_n2",
    ]
    return {k: out[k] for k in order + [k for k in out if k not in order] if k in out}


def _say(args, text: str) -> None:
    if not getattr(args, "quiet", False):
        print(text, file=sys.stderr, flush=True)


def cmd_cases(args) -> int:
    from ._config import case_names, case_path

    for name in case_names():
        first = case_path(name).read_text().splitlines()[0].lstrip("# ").strip()
        print(f"{name:15s} {first}")
    return 0


def cmd_simulate(args) -> int:
    """Timings go to summary.json: import (from loading this module: the model's
    modules), trace and compile or load (the compiled solve), solve, figures and gif [s]."""
    import jax
    import numpy as np

    from . import _figures
    from ._config import load_config
    from ._solve import check, compiled_solve, deadline, status
    from .files import csv_text, staged_dir, write_atomic, write_json

    timings = {"import": time.perf_counter() - _T0}
    if args.budget is not None and not args.budget > 0:
        raise CLIError(f"--budget: must be > 0 seconds, got {args.budget:g}")
    config = load_config(args.config, args.set)
    out = Path(args.out) if args.out else Path("out") / Path(args.config).stem
    exe = compiled_solve(config, timings, budget=args.budget is not None)
    if timings["source"] == "compiled":
        _say(
            args,
            f"compiled the solve in {timings['trace'] + timings['compile']:.1f} s "
            "(cached for the next run with these options)",
        )
    t0 = time.perf_counter()
    with deadline(args.budget) if args.budget is not None else contextlib.nullcontext():
        traj = jax.block_until_ready(exe(config.params))
    timings["solve"] = time.perf_counter() - t0
    stopped = status(traj.stats.result) == "budget"
    if not stopped:
        check(traj)
    traj = jax.tree_util.tree_map(np.asarray, traj)
    if stopped:  # keep the samples reached (at least t = 0), no figures
        reached = np.isfinite(traj.real_tip).all(axis=1) & np.isfinite(traj.q_se).all(axis=1)
        traj = jax.tree_util.tree_map(
            lambda x: x[reached] if x.shape[:1] == reached.shape else x, traj
        )
    # timings filled in below, before writing
    info = summary(traj, config, timings, Path(args.config).stem)
    if stopped:
        info["t_reached"] = float(traj.t[-1])
    with staged_dir(out, owned=SIMULATE_OUTPUTS) as tmp:
        write_atomic(tmp / "trajectory.csv", csv_text(*trajectory_table(traj)))
        kind = config.params.path.kind
        if stopped:
            write_json(tmp / "summary.json", info)
        elif not args.no_figures:
            t0 = time.perf_counter()
            _figures.write_all(traj, tmp / "figures", kind, gif=False, progress=not args.quiet)
            timings["figures"] = time.perf_counter() - t0
            if not args.no_gif:
                t0 = time.perf_counter()
                _figures.animation(traj, tmp / "figures" / "animation.gif")
                timings["gif"] = time.perf_counter() - t0
            write_json(tmp / "summary.json", info)
        else:
            write_json(tmp / "summary.json", info)
    if stopped:
        raise CLIError(
            f"--budget: the {args.budget:g} s wall-clock budget ran out at t = "
            f"{info['t_reached']:g} s of {config.options.t_end:g} s "
            f"({info['solver']['steps']} steps); {out}/trajectory.csv and summary.json hold "
            "the part reached",
            code=EXIT_FAILED,
        )
    if not args.quiet:
        path = (
            f"tip RMS {info['tip_rms_mm']:.3g} mm"
            if "tip_rms_mm" in info
            else f"joint angles RMS {info['angle_rms_deg']:.3g} deg"
        )
        print(
            f"{info['case']}: tracking RMS {info['tracking_rms_mm']:.3g} mm, {path}, "
            f"{info['solver']['name']} {info['solver']['steps']} steps, "
            f"solve {timings['solve']:.2f} s -> {out}/"
        )
    return 0


def _wrt(text: str) -> list[str]:
    return [w.strip() for w in text.split(",") if w.strip()]


def cmd_grad(args) -> int:
    import json

    import numpy as np

    from ._grad import Objective, value_and_grad

    config = _load(args)
    objective = Objective.parse(args.loss)
    t0 = time.perf_counter()
    value, grads, mode, _ = value_and_grad(config, _wrt(args.wrt), objective, args.mode)
    seconds = time.perf_counter() - t0
    grad = {k: np.asarray(v).tolist() for k, v in grads.items()}
    if not (
        np.isfinite(float(value)) and all(np.isfinite(np.asarray(v)).all() for v in grads.values())
    ):
        raise CLIError(
            "non-finite loss or gradient (the solve failed at these parameters)", EXIT_FAILED
        )
    print(
        json.dumps(
            {
                "loss": float(value),
                "grad": grad,
                "mode": mode,
                "seconds": seconds,
                "objective": objective.label,
            }
        )
    )
    return 0


def cmd_tune(args) -> int:
    import numpy as np

    from ._grad import Objective, TuningStopped, tune
    from ._paths import offset_shape

    if args.knots < 0:
        raise CLIError(f"--knots: must be >= 0, got {args.knots}")
    config = _load(args)
    if args.knots:
        # K zero knots, shaped for the path (tip or joints), as a config value, so they get
        # its checks (t_start < t_end with knots).
        p = config.params
        zeros = np.zeros((args.knots, *offset_shape(p.path.kind, p.n_segment)))
        config = _load(args, [f"command.offsets={zeros.tolist()}"])
    wrt = _wrt(args.wrt)
    if "command.offsets" in wrt and config.params.command.offsets.shape[0] == 0:
        raise CLIError("command.offsets: the config has no knots; add --knots K (e.g. 8)")
    out = Path(args.out)
    try:
        info = tune(
            config,
            wrt,
            Objective.parse(args.loss),
            args.steps,
            out,
            lr=args.lr,
            mode=args.mode,
            progress=not args.quiet,
            source=args.config,
        )
    except TuningStopped as e:
        raise CLIError(str(e), EXIT_FAILED) from None
    if "best_config" in info:
        _tip_comparison(config, info["best_config"], out / "tip_paths.png")
    if not args.quiet:
        print(
            f"objective {info['initial_loss']:.6g} -> {info['best_loss']:.6g} "
            f"({100 * info['improvement']:.1f}% lower) in {info['steps_run']} steps -> {out}/"
        )
    return 0


def _tip_comparison(before, after, path) -> None:
    import jax
    import numpy as np

    from ._figures import tip_paths
    from ._solve import simulate

    trajs = [jax.tree_util.tree_map(np.asarray, simulate(c)) for c in (before, after)]
    commanded = bool(np.any(np.asarray(after.params.command.offsets)))
    tip_paths(trajs[0], trajs[1], path, before.params.path.kind, commanded)


def cmd_sensitivity(args) -> int:
    from ._figures import sensitivity_bars
    from ._grad import SENSITIVITY_METRICS, sensitivities
    from .files import csv_text, staged_dir, write_atomic

    config = _load(args)
    rows, values = sensitivities(config)
    out = Path(args.out) if args.out else Path("out") / f"{Path(args.config).stem}_sensitivity"
    names = list(rows[0])
    with staged_dir(out, owned=("sensitivity.csv", "sensitivity.png")) as tmp:
        write_atomic(
            tmp / "sensitivity.csv", csv_text(names, [[r[n] for n in names] for r in rows])
        )
        sensitivity_bars(rows, SENSITIVITY_METRICS, tmp / "sensitivity.png", values)
    if not args.quiet:
        for m in SENSITIVITY_METRICS:
            top = sorted(rows, key=lambda r: -abs(r[f"elasticity_{m}"]))[:3]
            print(
                f"{m} = {values[m]:.4g}: most sensitive to "
                + ", ".join(f"{r['parameter']} ({r[f'elasticity_{m}']:+.3g})" for r in top)
            )
        print(f"-> {out}/")
    return 0


def cmd_sweep(args) -> int:
    import jax

    from ._figures import sweep_figures
    from ._sweep import parse_grid, sweep
    from .files import versions, write_json

    if args.cpu_devices is not None:
        use_cpu_devices(args.cpu_devices)
    config = _load(args)
    grid = dict(parse_grid(g) for g in args.grid)
    if len(grid) != len(args.grid):
        raise CLIError("--grid: a parameter is given twice")
    out = Path(args.out)
    result = sweep(
        config,
        grid,
        zipped=args.zip,
        chunk=args.chunk,
        out=out,
        resume=args.resume,
        progress=not args.quiet,
        budget_s=args.budget,
    )
    info = dict(
        result.summary,
        config=args.config,
        grid={k: v.tolist() for k, v in grid.items()},
        zip=args.zip,
        versions=versions(),
    )
    if jax.process_index() == 0:
        if not args.no_figures:
            info["figures"] = sweep_figures(result.table, list(grid), out, factorial=not args.zip)
        write_json(out / "summary.json", info)
    if not args.quiet:
        rate = info["sims_per_s"]
        print(
            f"{info['members']} members, {info['failures']} failed"
            + (f" ({info['not_run']} not run: --budget spent)" if info["not_run"] else "")
            + f", {info['wall_s']:.1f} s"
            + (f" ({rate:.1f} sims/s)" if rate else "")
            + f" on {len(info['devices'])} device(s) -> {out}/"
        )
    return 0


def cmd_bench(args) -> int:
    if args.repeats < 1:
        raise CLIError(f"--repeats: must be >= 1, got {args.repeats}")
    if args.peer_python is not None and not os.access(args.peer_python, os.X_OK):
        raise CLIError(f"--peer-python: not an executable file: {args.peer_python}")
    use_cpu_devices(args.cpu_devices)
    from . import bench
    from .envs.bench import bench_env

    return bench.main(args, {**bench.SECTIONS, "env": bench_env})


# `jaxphal train` options of --algo ppo only, and their defaults.
PPO_OPTIONS = dict(
    num_envs=128,
    rollout=32,
    lr=3e-4,
    hidden=128,
    dt=None,
    gamma=0.99,
    reward_scale=10.0,
    checkpoint_every=50,
    select_every=25,
    eval_episodes=16,
    init=None,
    stop_at=None,
)


def cmd_train(args) -> int:
    from .envs import ENVS
    from .train import ppo

    if args.env not in ENVS:
        raise CLIError(f"--env: expected one of {', '.join(sorted(ENVS))}, got {args.env!r}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out: {out} exists and is not a directory")
    if args.algo == "sb3":
        return _train_sb3(args, out)
    for key, value in PPO_OPTIONS.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    batch, minibatches = args.num_envs * args.rollout, ppo.PPOConfig.minibatches
    if args.steps < batch:
        raise CLIError(
            f"--steps: must be >= --num-envs x --rollout = {batch} (one iteration), "
            f"got {args.steps}"
        )
    if batch % minibatches:
        raise CLIError(
            f"--num-envs x --rollout: must be divisible by {minibatches}, "
            f"got {args.num_envs} x {args.rollout}"
        )
    if args.stop_at is not None and not batch <= args.stop_at <= args.steps:
        raise CLIError(
            f"--stop-at: must be in [--num-envs x --rollout, --steps] = [{batch}, "
            f"{args.steps}], got {args.stop_at}"
        )
    try:
        cfg = ppo.PPOConfig(
            env=args.env,
            total_steps=args.steps,
            num_envs=args.num_envs,
            rollout=args.rollout,
            lr=args.lr,
            hidden=args.hidden,
            seed=args.seed,
            dt=args.dt,
            gamma=args.gamma,
            reward_scale=args.reward_scale,
            select_every=args.select_every,
            init=args.init,
        )
    except ValueError as e:  # "field: rule", the field an option here
        field, rule = str(e).split(":", 1)
        raise CLIError(f"--{field.replace('_', '-')}:{rule}") from None
    if args.eval_episodes < 0:
        raise CLIError(f"--eval-episodes: must be >= 0, got {args.eval_episodes}")
    try:
        ppo.train(
            cfg,
            out,
            resume=args.resume,
            checkpoint_every=args.checkpoint_every,
            progress=not args.quiet,
            eval_episodes=args.eval_episodes,
            stop_at=args.stop_at,
        )
    except (FileNotFoundError, ValueError) as e:
        field, _, rule = str(e).partition(":")  # a PPOConfig field's error names its option
        if field in {f.name for f in dataclasses.fields(ppo.PPOConfig)}:
            raise CLIError(f"--{field.replace('_', '-')}:{rule}") from None
        raise CLIError(str(e)) from None
    print(
        json.dumps(
            {
                "out": str(out),
                "checkpoint": str(out / "checkpoint.eqx"),
                "best": str(out / "best.eqx"),
            }
        )
    )
    return 0


def _train_sb3(args, out: Path) -> int:
    """`jaxphal train --algo sb3`: SB3's PPO with its defaults (`jaxphal.train.sb3`)."""
    from .train import sb3

    given = [k for k in PPO_OPTIONS if getattr(args, k) is not None] + ["resume"] * args.resume
    if given:
        raise CLIError(
            f"--{given[0].replace('_', '-')}: an option of --algo ppo; "
            "--algo sb3 trains with SB3's defaults"
        )
    try:
        sb3._sb3()
    except ImportError as e:
        raise CLIError(f"--algo sb3: {e}") from None
    sb3.learn(sb3.SB3Config(args.env, args.steps, args.seed), out, progress=not args.quiet)
    print(json.dumps({"out": str(out), "model": str(out / "model.zip")}))
    return 0


def cmd_evaluate(args) -> int:
    from .envs import ENVS
    from .files import write_json
    from .train import _agent
    from .train.evaluate import evaluate, learning_curve, print_table
    from .train.ppo import interval_env, run_cost

    if args.episodes <= 0:
        raise CLIError(f"--episodes: must be > 0, got {args.episodes}")
    agents, metas, training, first = {}, [], {}, None
    for path in map(Path, args.checkpoint or ()):
        sb3 = path.suffix == ".zip"  # an SB3 run's model.zip, else a jaxphal PPO checkpoint
        meta_path = path.with_name("run.json") if sb3 else path.with_suffix(".json")
        if not path.is_file() or not meta_path.is_file():
            raise CLIError(f"--checkpoint: {path} (and {meta_path.name}) not found")
        try:
            if sb3:
                from .train import sb3 as sb3_runs

                model, meta = sb3_runs.load(path)
                policy, algo, run = sb3_runs.as_policy(model), "sb3_ppo", meta
            else:
                model, meta = _agent.load(path)
                policy, algo = _agent.as_policy(model), "ppo"
                run = path.with_name("checkpoint.json")  # the whole run (best.json: to its best)
                run = json.loads(run.read_text()) if run.is_file() else meta
            env_name = meta["sb3" if sb3 else "ppo"]["env"]
            trained = run_cost(run)  # with a warm start's (train --init)
        except Exception as e:  # noqa: BLE001  (a corrupt or foreign file, SB3 missing)
            raise CLIError(f"--checkpoint: {path}: cannot load ({type(e).__name__}: {e})") from None
        first = first or (path, env_name)
        if env_name != first[1]:
            raise CLIError(
                f"--checkpoint: {path} was trained on {env_name}, "
                f"{first[0]} on {first[1]}: one env per evaluation"
            )
        agents.setdefault(algo, []).append(policy)
        if not sb3:
            metas.append(meta)
        cost = training.setdefault(algo, {"wall_s": [], "env_steps": []})
        cost["wall_s"].append(trained["wall_s"])
        cost["env_steps"].append(trained["env_steps"])
    if first and args.env and args.env != first[1]:
        raise CLIError(f"--env: the checkpoints were trained on {first[1]}, got {args.env!r}")
    name = args.env or (first[1] if first else None)
    if name is None:
        raise CLIError("--env: required without --checkpoint")
    if name not in ENVS:
        raise CLIError(f"--env: expected one of {', '.join(sorted(ENVS))}, got {name!r}")
    if args.curve and not metas:
        raise CLIError("--curve: needs --checkpoint")
    dts = {m["ppo"].get("dt") for m in metas} | ({None} if "sb3_ppo" in agents else set())
    dts = dts or {None}  # SB3's runs (and baselines alone): the default interval
    if len(dts) > 1:
        raise CLIError(
            f"--checkpoint: trained at different control intervals {sorted(dts, key=str)}"
        )
    env, params = interval_env(name, dts.pop())
    rows = evaluate(env, params, agents, args.episodes, args.seed, training=training)
    print_table(rows, f"{name}: {args.episodes} episodes, seed {args.seed}")
    if args.json:
        write_json(args.json, rows)
    if args.curve:
        learning_curve(
            metas[0]["history"],
            args.curve,
            title=f"PPO on {name}",
            baselines={k: v["return_mean"] for k, v in rows.items() if k != "ppo"},
        )
    return 0


def cmd_cache(args) -> int:
    from . import cache

    directory = cache.cache_dir()
    if directory is None:
        print("the disk cache is off (JAXPHAL_CACHE_DIR=off)")
        return 0
    if args.clear:
        print(f"removed {cache.clear()} compiled program(s) from {directory}")
        return 0
    entries = list(directory.glob("*.jaxexe")) if directory.exists() else []
    size = sum(e.stat().st_size for e in entries) / 2**20
    print(f"{directory}: {len(entries)} compiled program(s), {size:.0f} MB")
    return 0


def _positive(kind):
    """argparse type: a number of `kind` that is > 0 (one-line error otherwise)."""

    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind.__name__}, got {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return value

    return parse


def _seed(text):
    """argparse type: a random seed, a whole number in [0, 2**32)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected int, got {text!r}") from None
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"must be in [0, 2**32), got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(
        prog="jaxphal",
        description="Differentiable JAX simulator of a phalange moved by four Hill "
        "muscle-tendon units (bond-graph model; docs/model.md), its gradients, sweeps and "
        "learning environments.",
    )
    parser.add_argument("--version", action="version", version=f"jaxphal {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "cases",
        help="list the shipped cases (usable by name as CASE)",
        description="List the shipped cases with their one-line descriptions.",
    )
    p.set_defaults(func=cmd_cases)

    p = sub.add_parser(
        "simulate",
        help="simulate one config; write trajectory.csv, summary.json, figures/",
        description="Simulate a config and write DIR/trajectory.csv (SI units), "
        "DIR/summary.json (tracking errors, forces, solver steps, timings) and "
        "DIR/figures/*.png + animation.gif (the paper's Figs. 6-21 for the case).",
    )
    _add_config_args(p)
    p.add_argument("--out", metavar="DIR", help="output directory (default: out/<case name>)")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument("--no-gif", action="store_true", help="skip the animation")
    p.add_argument(
        "--budget",
        type=float,
        metavar="SECONDS",
        help="wall-clock budget of the solve: stop when spent, writing the trajectory "
        "reached (no figures) and exiting 1",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars or summary line")
    p.set_defaults(func=cmd_simulate)

    objective_help = (
        "objective: default (tracking_mse_mm2 + active_effort, each normalised "
        "at the start) or NAME[=WEIGHT],... from tracking_mse_mm2, tip_mse_mm2 (tip "
        "paths), angle_mse_deg2 (joint paths), effort, active_effort, peak_force, "
        "slack_penalty"
    )
    p = sub.add_parser(
        "grad",
        help="objective and its gradient w.r.t. parameters, as JSON",
        description="Print {loss, grad: {path: value}, mode, seconds} as one JSON object. "
        "Gradients go through the adaptive implicit solve (forward or reverse mode).",
    )
    _add_config_args(p)
    p.add_argument(
        "--wrt",
        required=True,
        metavar="PATHS",
        help="comma-separated traced parameters, e.g. controller.kp,controller.rd",
    )
    _add_per_mtu_arg(p)
    p.add_argument("--loss", default="tracking_mse_mm2", help=objective_help)
    p.add_argument(
        "--mode",
        default="auto",
        choices=("auto", "forward", "reverse"),
        help="AD mode; auto = forward for <= 4 numbers, else reverse",
    )
    p.set_defaults(func=cmd_grad)

    p = sub.add_parser(
        "tune",
        help="gradient-tune parameters (optax Adam); writes history, best.toml, figure",
        description="Tune parameters with Adam on log-parameters (positive ones) and "
        "gradient clipping. DIR gets history.csv (every step), best.toml (a complete "
        "config), summary.json, loss_curve.png and tip_paths.png. A gain given once for "
        "every MTU is tuned as one number; with --per-mtu (or one value per MTU in the "
        "config) each MTU's gain is tuned. With --wrt command.offsets it optimises the "
        "commanded path (trajectory optimisation): the tip path's offsets [m] on tip "
        "paths (loss e.g. tip_mse_mm2), the joint angles' [rad] on joint paths (loss e.g. "
        "angle_mse_deg2).",
    )
    _add_config_args(p)
    p.add_argument("--wrt", required=True, metavar="PATHS", help="comma-separated parameters")
    _add_per_mtu_arg(p)
    p.add_argument("--steps", type=int, required=True, help="optimisation steps")
    p.add_argument("--loss", default="default", help=objective_help)
    p.add_argument(
        "--lr",
        type=float,
        default=0.05,
        help="Adam learning rate (log-parameters: 0.05 = ~5%% per step)",
    )
    p.add_argument(
        "--knots",
        type=int,
        default=0,
        help="start command.offsets at K zero knots (trajectory optimisation), each the "
        "tip's [x, y, z] (tip paths) or one [x, y, z] per joint (joint paths)",
    )
    p.add_argument("--mode", default="auto", choices=("auto", "forward", "reverse"))
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=cmd_tune)

    p = sub.add_parser(
        "sensitivity",
        help="normalised sensitivities of tracking, peak force and effort",
        description="d log(metric) / d log(parameter) of tracking_mse_mm2, peak tendon force "
        "and effort with respect to every physical and controller parameter the model reads "
        "(reverse mode): segments, joints, the path's drive, gains, MTU values and "
        "geometry (origins, via points, insertions: the moment arms). Writes "
        "DIR/sensitivity.csv and DIR/sensitivity.png.",
    )
    _add_config_args(p)
    _add_per_mtu_arg(p)
    p.add_argument("--out", metavar="DIR", help="default: out/<config>_sensitivity")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=cmd_sensitivity)

    p = sub.add_parser(
        "sweep",
        help="vmapped parameter sweep over all devices; results.csv, figures",
        description="Simulate every member of a parameter grid, vmapped in chunks that are "
        "split over all JAX devices. DIR gets results.csv (swept values, metrics, status "
        "per member; rebuilt as each chunk finishes), chunks/, summary.json and a heat map "
        "(two swept parameters) or line plots (one). Interrupted? Rerun with --resume.",
    )
    _add_config_args(p)
    p.add_argument(
        "--grid",
        action="append",
        required=True,
        metavar="PATH=SPEC",
        help="swept parameter: PATH=start:stop:count (inclusive, even), "
        "PATH=start:stop:count:log, or PATH=a,b,c; PATH may index, e.g. "
        "joint.kr[0]; repeatable (full factorial unless --zip)",
    )
    p.add_argument("--zip", action="store_true", help="pair the grids element-wise")
    _add_per_mtu_arg(p)
    p.add_argument(
        "--chunk",
        type=int,
        metavar="N",
        help="members per device per compiled call (default: all at once; on CPU one at "
        "a time for a chain, where that is faster); bounds memory and sets the resume "
        "granularity",
    )
    p.add_argument(
        "--cpu-devices",
        type=int,
        metavar="N",
        help="split the CPU into N JAX devices, e.g. one per core (default: "
        "1 unless JAX_NUM_CPU_DEVICES or XLA_FLAGS set a count); each device "
        "compiles the sweep, in turn",
    )
    p.add_argument("--resume", action="store_true", help="continue an interrupted sweep in DIR")
    p.add_argument(
        "--budget",
        type=float,
        metavar="SECONDS",
        help="wall-clock budget: no chunk starts after it; finished members are kept, "
        "the rest marked not_run (complete them with --resume)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser(
        "bench",
        help="time jaxphal against the SciPy reference, side by side",
        description="Side by side in one run: start-up of `jaxphal simulate` (first and "
        "repeat run), warm solve and compile of the 60 s flexion case next to the test "
        "suite's NumPy/SciPy reference (source checkouts), gradients, sweeps and env "
        "throughput, as ratios.",
    )
    p.add_argument("--config", default="flexion", metavar="CASE", help="case to time")
    p.add_argument("--repeats", type=int, default=5, help="warm runs to take the best of")
    p.add_argument("--skip-reference", action="store_true", help="do not run the SciPy reference")
    p.add_argument(
        "--only",
        metavar="SECTIONS",
        help="comma-separated sections: startup, simulate, finger, grad, sweep, lsoda "
        "(against numba + numbalsoda: the lsoda extra; skipped without it), env (default: "
        "these), gains (the gain range of every case: tens of minutes)",
    )
    p.add_argument("--json", metavar="FILE", help="also write the numbers as JSON")
    p.add_argument(
        "--cpu-devices",
        type=int,
        metavar="N",
        help="JAX CPU devices (default: one per usable core unless "
        "JAX_NUM_CPU_DEVICES or XLA_FLAGS set a count); the sweep section times "
        "one device and all of them",
    )
    p.add_argument(
        "--peer-python",
        metavar="PY",
        help="the Python of a venv with MyoSuite (it needs gymnasium < 1.3): the env "
        "section then times MyoSuite's finger env in it, in rounds with jaxphal's",
    )
    p.add_argument(
        "--profile",
        metavar="DIR",
        help="run each section under XLA's profiler: a trace per section in DIR "
        "(TensorBoard, Perfetto) and its compiled programs' time by kind of XLA op",
    )
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser(
        "train",
        help="train PPO on a learning environment (checkpoints, metrics, eval)",
        description="PPO (equinox + optax) on a JAX-native env. DIR gets checkpoint.eqx/.json "
        "and optimizer.eqx (every --checkpoint-every iterations, atomically; --resume "
        "continues), best.eqx/.json (the best periodic scoring), metrics.csv, "
        "learning_curve.png and eval.json. A new run (no --resume) first removes an earlier "
        "run's files from DIR.",
    )
    p.add_argument(
        "--env",
        default="PhalangeTrack",
        help="PhalangeTrack, PhalangeReach, FingerPose, FingerReach or FingerTrack",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory, e.g. runs/track")
    p.add_argument(
        "--algo",
        choices=("ppo", "sb3"),
        default="ppo",
        help="ppo: jaxphal's PPO on the JAX-native env (the options below); sb3: "
        "Stable-Baselines3's PPO with its defaults on the Gymnasium env (the sb3 extra), "
        "DIR gets model.zip and run.json",
    )
    p.add_argument("--steps", type=_positive(int), default=3_000_000, help="total env steps")
    p.add_argument("--num-envs", type=_positive(int), help="default 128")
    p.add_argument("--rollout", type=_positive(int), help="steps per env per iteration (32)")
    p.add_argument("--lr", type=_positive(float), help="default 3e-4")
    p.add_argument("--hidden", type=_positive(int), help="default 128")
    p.add_argument(
        "--dt",
        type=_positive(float),
        help="control interval [s] (default 0.01), a whole number of the env's substeps "
        "(the phalange's 5 ms, the finger's 1 ms)",
    )
    p.add_argument(
        "--gamma",
        type=float,
        help="discount per control interval, default 0.99 (the same in seconds at --dt "
        "0.002: 0.998)",
    )
    p.add_argument(
        "--reward-scale",
        type=_positive(float),
        help="rewards x this / (10 dt) in PPO's losses, default 10 (tip errors in mm); "
        "the finger's errors in deg want ~0.05",
    )
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument(
        "--stop-at",
        type=_positive(int),
        metavar="STEPS",
        help="stop after the iteration that reaches this many env steps, as at the end "
        "(checkpoint, scoring, evaluation); the learning rate keeps --steps' schedule, "
        "so --resume with a later --stop-at takes the run further",
    )
    p.add_argument("--checkpoint-every", type=_positive(int), metavar="ITERS", help="default 50")
    p.add_argument(
        "--select-every",
        type=int,
        metavar="ITERS",
        help="iterations between scorings of the mean-action policy on 16 fixed episodes "
        "for best.eqx, default 25 (0: best.eqx is the last); on the finger at --dt 0.002 "
        "a scoring cost as much as 16-24 iterations of training",
    )
    p.add_argument("--eval-episodes", type=int, help="default 16; 0: skip the final evaluation")
    p.add_argument(
        "--init",
        metavar="FILE",
        help="start from this checkpoint's weights and observation normaliser (a "
        "checkpoint.eqx or best.eqx of an env with the same observation and action sizes, "
        "e.g. FingerTrack from FingerPose) instead of a fresh network",
    )
    p.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.eqx")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "evaluate",
        help="score a trained agent next to the baseline policies",
        description="Run the agents (mean action; one per checkpoint), the paper's PD CNS, "
        "zero, random and pre-tension policies on the same fixed episodes of the checkpoints' "
        "env, at their control interval; print the table: mean and 95 % stratified "
        "bootstrap interval (seeds, then episodes) of return and errors, fraction "
        "terminated, training time and env steps.",
    )
    p.add_argument(
        "--checkpoint",
        metavar="FILE",
        nargs="+",
        help="checkpoint.eqx or best.eqx from `jaxphal train`, or model.zip from `jaxphal "
        "train --algo sb3`, one per training seed (omit: baselines only)",
    )
    p.add_argument("--env", help="env (default: the checkpoint's)")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--json", metavar="FILE", help="write the table here")
    p.add_argument("--curve", metavar="PNG", help="write the learning curve with the baselines")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser(
        "cache",
        help="show or clear the cache of compiled solves",
        description="The cache directory ($JAXPHAL_CACHE_DIR, default "
        "$XDG_CACHE_HOME/jaxphal or ~/.cache/jaxphal; JAXPHAL_CACHE_DIR=off disables it) "
        "and its size.",
    )
    p.add_argument("--clear", action="store_true", help="delete every cached program")
    p.set_defaults(func=cmd_cache)
    return parser


class _Parser(argparse.ArgumentParser):
    """argparse with `jaxphal: error: ...` on one line and exit status 2."""

    def error(self, message):
        sys.stderr.write(f"jaxphal: error: {message}\n")
        raise SystemExit(EXIT_USAGE)


def one_thread_pool(args) -> None:
    """``PJRT_NPROC=1`` (XLA's CPU thread pool with one thread) unless it is set, for the
    commands that run single solves (simulate, grad, tune, sensitivity) and for a bench
    on one CPU device: a solve is a long chain of small ops, and handing them to pool
    threads on other cores cost more than they saved (docs/performance.md, "One
    thread"). Batched work (sweeps, PPO) keeps JAX's pool: not measured to gain. Takes
    effect only before JAX's CPU backend starts; GPUs are unaffected."""
    single = (cmd_simulate, cmd_grad, cmd_tune, cmd_sensitivity)
    if args.func in single or (args.func is cmd_bench and args.cpu_devices == 1):
        os.environ.setdefault("PJRT_NPROC", "1")


def main(argv: list[str] | None = None) -> int:
    if "equinox" not in sys.modules:  # runtime checks as NaN + result codes: cacheable
        os.environ.setdefault("EQX_ON_ERROR", "nan")
    args = build_parser().parse_args(argv)
    one_thread_pool(args)
    from equinox import EquinoxRuntimeError

    from ._config import ConfigError
    from ._solve import SimulationError

    try:
        return args.func(args)
    except (ConfigError, CLIError) as e:
        print(f"jaxphal: error: {e}", file=sys.stderr)
        return getattr(e, "code", EXIT_USAGE)
    except SimulationError as e:
        print(f"jaxphal: error: {e}", file=sys.stderr)
        return EXIT_FAILED
    except EquinoxRuntimeError as e:  # a runtime check inside a solve or its derivative
        from ._grad import runtime_reason

        print(f"jaxphal: error: solve failed: {runtime_reason(e)}", file=sys.stderr)
        return EXIT_FAILED
    except OSError as e:
        print(f"jaxphal: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("jaxphal: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
