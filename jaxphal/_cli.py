"""Command line: `jaxphal simulate | bench | ...` (see `jaxphal --help`).

Bad input ends with one line on stderr, `jaxphal: error: ...`, and exit status 2;
a failed solve with exit status 1. Outputs are staged and renamed into place, so a
run that fails leaves no partial files.
"""

from __future__ import annotations

import argparse
import io
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np

from ._config import ConfigError, load_config

EXIT_USAGE, EXIT_FAILED = 2, 1


class CLIError(Exception):
    """A one-line message for the user; `code` is the exit status."""

    def __init__(self, message: str, code: int = EXIT_USAGE):
        super().__init__(message)
        self.code = code


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="TOML config, e.g. configs/flexion.toml")
    p.add_argument(
        "--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
        help="override one config value (TOML syntax: 2e4, [1, 2, 3], \"kvaerno4\"); repeatable",
    )


def versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0]}
    for pkg in ("jaxphal", "jax", "jaxlib", "diffrax", "equinox", "optax", "numpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def trajectory_table(traj) -> tuple[list[str], np.ndarray]:
    """Column names and values of `trajectory.csv` (SI units, one row per saved time)."""
    n = traj.q_se.shape[1]
    cols: list[tuple[str, np.ndarray]] = [("t", traj.t)]
    for name in ("real_com", "virtual_com", "real_tip", "virtual_tip"):
        cols += [(f"{name}_{a}", getattr(traj, name)[:, k]) for k, a in enumerate("xyz")]
    for name in ("q_se", "q_pe", "f_se", "f_pe", "f_cf", "eps", "f_de", "tendon_length"):
        cols += [(f"{name}_{i + 1}", getattr(traj, name)[:, i]) for i in range(n)]
    cols.append(("desired_angle", traj.desired_angle))
    for name in ("desired_tip", "real_angle", "virtual_angle"):
        cols += [(f"{name}_{a}", getattr(traj, name)[:, k]) for k, a in enumerate("xyz")]
    if traj.energy is not None:
        cols.append(("energy_residual", traj.energy.residual))
    return [c[0] for c in cols], np.column_stack([np.asarray(c[1]) for c in cols])


def _csv(names, values) -> str:
    buf = io.StringIO()
    np.savetxt(buf, values, delimiter=",", header=",".join(names), comments="", fmt="%.12g")
    return buf.getvalue()


def summary(traj, config, compile_s: float, run_s: float) -> dict:
    from . import _metrics as m
    from ._solve import status

    f = lambda x: float(np.asarray(x))  # noqa: E731
    vec = lambda x: [float(v) for v in np.asarray(x)]  # noqa: E731
    out = {
        "case": config.params.path.kind,
        "status": status(traj.stats.result),
        "tracking_rms_mm": f(m.tracking_rms_mm(traj)),
        "tracking_max_mm": f(np.max(np.linalg.norm(np.asarray(traj.real_com - traj.virtual_com), axis=1)) * 1e3),
        "tip_rms_mm": f(m.tip_rms_mm(traj)),
        "tip_max_mm": f(m.tip_max_mm(traj)),
        "f_se_peak_n": vec(m.peak_force(traj)),
        "f_se_min_n": vec(m.min_force(traj)),
        "f_cf_peak_n": vec(np.max(np.asarray(traj.f_cf), axis=0)),
        "f_cf_min_n": vec(np.min(np.asarray(traj.f_cf)[1:], axis=0)),
        "slack_mtus": [i + 1 for i, v in enumerate(np.asarray(m.min_force(traj))) if v <= 0.0],
        "effort_n2": f(m.effort(traj)),
        "solver": {
            "name": config.options.solver,
            "steps": int(traj.stats.num_steps),
            "accepted": int(traj.stats.num_accepted),
            "rejected": int(traj.stats.num_rejected),
        },
        "compile_s": compile_s,
        "run_s": run_s,
        "versions": versions(),
    }
    if traj.energy is not None:
        out["energy_residual_max_j"] = f(np.max(np.abs(np.asarray(traj.energy.residual))))
        out["energy_residual_relative"] = f(m.energy_residual(traj))
    return out


def cmd_simulate(args) -> int:
    import jax

    from . import _figures
    from ._io import staged_dir, write_atomic, write_json
    from ._solve import _solve_jit, check

    config = load_config(args.config, args.set)
    out = Path(args.out) if args.out else Path("out") / Path(args.config).stem
    progress = not args.quiet
    t0 = time.perf_counter()
    compiled = _solve_jit.lower(config.params, config.options, progress).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    traj = jax.block_until_ready(compiled(config.params, config.options, progress))
    run_s = time.perf_counter() - t0
    check(traj)
    info = summary(traj, config, compile_s, run_s)
    with staged_dir(out) as tmp:
        write_atomic(tmp / "trajectory.csv", _csv(*trajectory_table(traj)))
        write_json(tmp / "summary.json", info)
        if not args.no_figures:
            _figures.write_all(traj, tmp / "figures", config.params.path.kind, gif=not args.no_gif,
                               progress=progress)
    if not args.quiet:
        print(
            f"{info['case']}: tracking RMS {info['tracking_rms_mm']:.3g} mm, tip RMS "
            f"{info['tip_rms_mm']:.3g} mm, {info['solver']['steps']} steps, compile "
            f"{compile_s:.1f} s, run {run_s:.2f} s -> {out}/"
        )
    return 0


def cmd_bench(args) -> int:
    from ._bench import main as bench

    return bench(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxphal",
        description="Differentiable JAX simulator of a phalange moved by four Hill "
        "muscle-tendon units (bond-graph model; see MODEL.md).",
    )
    parser.add_argument("--version", action="version", version=f"jaxphal {versions()['jaxphal']}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "simulate", help="simulate one config; write trajectory.csv, summary.json, figures/",
        description="Simulate a config and write DIR/trajectory.csv (SI units), "
        "DIR/summary.json (tracking errors, forces, solver steps, timings) and "
        "DIR/figures/*.png + animation.gif (the paper's Figs. 6-21 for the case).",
    )
    _add_config_args(p)
    p.add_argument("--out", metavar="DIR", help="output directory (default: out/<config name>)")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument("--no-gif", action="store_true", help="skip the animation (the slowest figure)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars or summary line")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser(
        "bench", help="time jaxphal against the SciPy reference, side by side",
        description="Warm run time, compile time and step counts of the 60 s flexion case, "
        "next to the test suite's NumPy/SciPy reference on the same machine, as ratios.",
    )
    p.add_argument("--config", default="configs/flexion.toml", help="case to time")
    p.add_argument("--repeats", type=int, default=5, help="warm runs to take the best of")
    p.add_argument("--skip-reference", action="store_true", help="do not run the SciPy reference")
    p.add_argument("--only", metavar="SECTIONS", help="comma-separated sections (default: all)")
    p.add_argument("--json", metavar="FILE", help="also write the numbers as JSON")
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    from ._solve import SimulationError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, CLIError) as e:
        print(f"jaxphal: error: {e}", file=sys.stderr)
        return getattr(e, "code", EXIT_USAGE)
    except SimulationError as e:
        print(f"jaxphal: error: {e}", file=sys.stderr)
        return EXIT_FAILED
    except OSError as e:
        print(f"jaxphal: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("jaxphal: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
