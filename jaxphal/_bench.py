"""`jaxphal bench`: speed measured side by side in one run, printed as ratios.

Sections (``--only``): ``simulate`` - one warm 60 s flexion solve and its compile time,
next to the test suite's NumPy/SciPy reference (tests/reference.py) at the same
tolerances. Timings are best-of-N wall clock on this machine.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
import time
from pathlib import Path

import jax

from ._cli import CLIError, versions
from ._config import load_config


def _reference_module():
    path = Path(__file__).resolve().parent.parent / "tests" / "reference.py"
    if not path.exists():
        raise CLIError(f"{path}: SciPy reference not found (run bench from a source checkout)")
    spec = importlib.util.spec_from_file_location("jaxphal_reference", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up here
    spec.loader.exec_module(mod)
    return mod


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return min(times)


def bench_simulate(args) -> dict:
    from ._solve import _solve_jit

    cfg = load_config(args.config)
    rows = {}
    for label, energy in (("jaxphal (dynamics only)", False), ("jaxphal (+ energy ledger)", True)):
        opts = dataclasses.replace(cfg.options, energy=energy)
        t0 = time.perf_counter()
        compiled = _solve_jit.lower(cfg.params, opts, False).compile()
        compile_s = time.perf_counter() - t0
        traj = compiled(cfg.params, opts, False)
        warm = best_of(lambda: compiled(cfg.params, opts, False), args.repeats)
        rows[label] = {
            "warm_s": warm, "compile_s": compile_s,
            "steps": int(traj.stats.num_steps), "accepted": int(traj.stats.num_accepted),
            "rejected": int(traj.stats.num_rejected),
        }
    if not args.skip_reference:
        ref = _reference_module()
        params = ref.load(args.config)
        o = cfg.options
        for method in ("LSODA", "Radau"):
            warm = best_of(lambda: ref.simulate(params, rtol=o.rtol, atol=o.atol, method=method),
                           max(1, args.repeats // 2))
            rows[f"SciPy reference ({method})"] = {"warm_s": warm}
    base = rows["jaxphal (dynamics only)"]["warm_s"]
    print(f"\n== simulate: {args.config}, t_end = {cfg.options.t_end:g} s, "
          f"rtol = {cfg.options.rtol:g}, atol = {cfg.options.atol:g}, best of {args.repeats}")
    print(f"{'':30s} {'warm [s]':>10s} {'compile [s]':>12s} {'steps (acc/rej)':>16s} "
          f"{'ratio':>8s}")
    for label, r in rows.items():
        steps = f"{r['steps']} ({r['accepted']}/{r['rejected']})" if "steps" in r else "-"
        comp = f"{r['compile_s']:.1f}" if "compile_s" in r else "-"
        r["ratio_vs_jaxphal"] = r["warm_s"] / base
        print(f"{label:30s} {r['warm_s']:10.3f} {comp:>12s} {steps:>16s} "
              f"{r['ratio_vs_jaxphal']:7.1f}x")
    return rows


SECTIONS = {"simulate": bench_simulate}


def main(args) -> int:
    only = args.only.split(",") if args.only else list(SECTIONS)
    unknown = [s for s in only if s not in SECTIONS]
    if unknown:
        raise CLIError(f"--only: unknown section {unknown[0]!r}; expected {', '.join(SECTIONS)}")
    report = {"versions": versions(), "device": str(jax.devices()[0])}
    for name in only:
        report[name] = SECTIONS[name](args)
    if args.json:
        from ._io import write_json

        write_json(args.json, report)
    return 0

