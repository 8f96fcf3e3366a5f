"""`jaxphal bench`: speed measured side by side in one run, printed as ratios.

Sections (``--only``):
- ``startup``: `jaxphal simulate` with figures and GIF in a fresh process, first with an
  empty compile cache and then again, phase by phase;
- ``simulate``: one warm 60 s flexion solve and its compile time with Rodas4 and with
  Kvaerno5, next to the test suite's NumPy/SciPy reference (tests/reference.py, source
  checkouts) at the same tolerances;
- ``finger``: ``simulate``'s table for the index finger's 30 s grasp, with its state
  size, next to the SciPy reference (BDF, Radau);
- ``grad``: forward- and reverse-mode gradients of the 60 s flexion loss with respect to
  K_P and R_D, as multiples of one forward solve, with compile times (JAX's tracing and
  lowering, and XLA's compile, apart);
- ``sweep``: warm vmapped sweeps of 64 and 256 members in sims/s on one device and on
  all (`jaxphal bench` makes one CPU device per core), with Kvaerno5 and with Rodas4,
  next to a Python loop over `simulate` (each solver) and the SciPy
  reference, with peak memory;
- ``lsoda`` (with the ``lsoda`` extra, numba and numbalsoda; skipped without): one warm
  solve of the config (the 60 s flexion; ``--config finger``: the finger's 30 s grasp)
  and a 256-member K_P sweep next to the test suite's reference
  right-hand side in numba under numbalsoda's LSODA (tests/reference_numba.py, source
  checkouts) in a serial loop, with each solve's COM error against a tight reference,
  and both again with jaxphal's tolerances loosened to numbalsoda's accuracy;
- ``env`` (added by the CLI from `jaxphal.envs.bench`): env steps/s of one Gymnasium env
  (also at MyoSuite's 20 ms control interval), a 64-env vector env and 256 JAX-native
  envs stepped inside `lax.scan`, and with
  ``--peer-python`` MyoSuite's finger env in that interpreter, in rounds with them;
- ``gains`` (only with ``--only``: tens of minutes): the K_P x R_D gain range of every
  case, swept in one pass and with slow members re-run, steps per member and the
  single-solve times of the paper's gains, the median member and the slowest.
Timings are best-of-N wall clock on this machine. With ``--profile DIR`` each section
also runs under XLA's profiler (a trace per section under DIR, for TensorBoard or
Perfetto) and prints where its compiled programs spent their time, by kind of XLA op
(`op_times`; a trace keeps its first 1M events, a few seconds of small ops).
"""

from __future__ import annotations

import collections
import dataclasses
import gzip
import importlib.metadata
import importlib.util
import itertools
import json
import re
import sys
import time
import warnings
from pathlib import Path

import jax

from ._config import ConfigError, load_config
from .files import versions


def _reference_module(name: str = "reference"):
    """tests/`name`.py of this source checkout (the SciPy reference; its numba version)."""
    path = Path(__file__).resolve().parent.parent / "tests" / f"{name}.py"
    if not path.exists():
        raise ConfigError(
            f"{path}: the test suite's references are part of a source checkout; "
            "run bench there or pass --skip-reference"
        )
    spec = importlib.util.spec_from_file_location(f"jaxphal_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up here
    spec.loader.exec_module(mod)
    return mod


def best_of_each(fns: dict, repeats: int) -> dict:
    """Best-of-`repeats` wall time [s] of each function, timed in rounds (one call of each
    per round), so that drifts of this shared machine's speed hit all of them alike."""
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeats):
        for key, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            best[key] = min(best[key], time.perf_counter() - t0)
    return best


def best_of(fn, repeats: int) -> float:
    return best_of_each({None: fn}, repeats)[None]


def reference_times(
    config_path, options, repeats: int, methods=("LSODA", "Radau")
) -> dict[str, float]:
    """Best-of-`repeats` wall time [s] of the SciPy reference (each of `methods`) at the
    solver tolerances of `options`: Radau and BDF with the reference's Jacobian, LSODA
    differencing its own (one rhs call per column), as in the published ratios."""
    from ._config import case_path

    ref = _reference_module()
    params = ref.load(case_path(config_path))
    return {
        method: best_of(
            lambda m=method: ref.simulate(
                params, rtol=options.rtol, atol=options.atol, method=m, jac=m != "LSODA"
            ),
            repeats,
        )
        for method in methods
    }


def bench_startup(args) -> dict:
    """`jaxphal simulate CASE` with figures and GIF as a user runs it, in a fresh process:
    first with an empty cache (trace and compile), then again (the solve loaded from the
    cache), each phase timed inside the process; "python, other" is the rest of the wall
    time (interpreter start, `import jaxphal`, argument parsing)."""
    import json
    import os
    import subprocess
    import tempfile

    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "JAXPHAL_CACHE_DIR": os.path.join(tmp, "cache")}
        env.pop("EQX_ON_ERROR", None)
        for run in ("first run", "repeat run"):
            out = os.path.join(tmp, "out")
            t0 = time.perf_counter()
            done = subprocess.run(
                [sys.executable, "-m", "jaxphal", "simulate", args.config, "--out", out, "-q"],
                env=env,
                capture_output=True,
                text=True,
            )
            wall = time.perf_counter() - t0
            if done.returncode:
                raise ConfigError(f"bench startup: jaxphal simulate failed: {done.stderr.strip()}")
            with open(os.path.join(out, "summary.json")) as f:
                timings = json.load(f)["timings"]
            phases = {
                k: timings[k]
                for k in ("import", "trace", "compile", "load", "solve", "figures", "gif")
                if k in timings
            }
            rows[run] = {
                "wall_s": wall,
                "cache": timings["source"],
                **phases,
                "python, other": wall - sum(phases.values()),
            }
    print(
        f"\n== startup: jaxphal simulate {args.config} (figures and GIF), fresh process, "
        "empty cache then warm [s]"
    )
    names = [
        "wall_s",
        "python, other",
        "import",
        "trace",
        "compile",
        "load",
        "solve",
        "figures",
        "gif",
    ]
    print(f"{'':12s}" + "".join(f"{n.removesuffix('_s'):>14s}" for n in names) + f"{'cache':>10s}")
    for run, r in rows.items():
        cells = "".join(f"{r[n]:14.2f}" if n in r else f"{'-':>14s}" for n in names)
        print(f"{run:12s}{cells}{r['cache']:>10s}")
    return rows


def bench_simulate(args, reference=("LSODA", "Radau"), reference_repeats=None) -> dict:
    """Warm solve and compile (not cached) of each solver, with and without the energy
    ledger, timed in rounds, next to the SciPy reference (its `reference` methods, best
    of `reference_repeats`, default half the repeats)."""
    from ._solve import _solve_for

    cfg = load_config(args.config)
    rows, calls = {}, {}
    for solver in ("rodas4", "kvaerno5"):
        for energy in (False, True):
            opts = dataclasses.replace(cfg.options, solver=solver, energy=energy)
            label = f"jaxphal {solver} ({'+ energy ledger' if energy else 'dynamics only'})"
            t0 = time.perf_counter()
            compiled = _solve_for(opts).lower(cfg.params).compile()
            compile_s = time.perf_counter() - t0
            traj = compiled(cfg.params)
            calls[label] = lambda c=compiled: c(cfg.params)
            rows[label] = {
                "compile_s": compile_s,
                "steps": int(traj.stats.num_steps),
                "accepted": int(traj.stats.num_accepted),
                "rejected": int(traj.stats.num_rejected),
            }
    for label, warm in best_of_each(calls, args.repeats).items():
        rows[label]["warm_s"] = warm
    if not args.skip_reference:
        repeats = reference_repeats or max(1, args.repeats // 2)
        for method, warm in reference_times(
            args.config, cfg.options, repeats, methods=reference
        ).items():
            rows[f"SciPy reference ({method})"] = {"warm_s": warm}
    base = rows["jaxphal rodas4 (dynamics only)"]["warm_s"]
    print(
        f"\n== simulate: {args.config}, t_end = {cfg.options.t_end:g} s, "
        f"rtol = {cfg.options.rtol:g}, atol = {cfg.options.atol:g}, best of {args.repeats}"
    )
    print(
        f"{'':38s} {'warm [s]':>10s} {'compile [s]':>12s} {'steps (acc/rej)':>16s} {'x rodas4':>9s}"
    )
    for label, r in rows.items():
        steps = f"{r['steps']} ({r['accepted']}/{r['rejected']})" if "steps" in r else "-"
        comp = f"{r['compile_s']:.1f}" if "compile_s" in r else "-"
        r["ratio_vs_jaxphal"] = r["warm_s"] / base
        print(
            f"{label:38s} {r['warm_s']:10.3f} {comp:>12s} {steps:>16s} "
            f"{r['ratio_vs_jaxphal']:8.1f}x"
        )
    return rows


def bench_grad(args) -> dict:
    """Cost of the gradient of tracking_mse_mm2 with respect to scale factors of K_P and
    R_D (scalars or one per MTU) in forward and reverse mode, as a multiple of one
    forward solve of the same loss (all three timed in rounds)."""
    import jax.numpy as jnp

    from . import _metrics
    from ._config import set_param
    from ._grad import rollout
    from ._solve import resolved, solve

    cfg = load_config(args.config, ["sim.energy=false"])

    ctl = cfg.params.controller

    def loss(theta, mode):  # theta scales K_P and R_D (scalars or one per MTU)
        p = set_param(cfg.params, "controller.kp", ctl.kp * theta[0])
        p = set_param(p, "controller.rd", ctl.rd * theta[1])
        if mode is None:  # a plain forward solve: the default solver of `simulate`
            return _metrics.tracking_mse_mm2(solve(p, cfg.options, throw=False))
        return _metrics.tracking_mse_mm2(rollout(p, cfg.options, mode=mode))

    theta = jnp.ones(2)
    solver = resolved(cfg.options, differentiated=True).solver
    fns = {
        f"loss (forward solve, {solver})": jax.jit(lambda th: loss(th, "reverse")),
        f"loss ({resolved(cfg.options, False).solver}, as simulate)": jax.jit(
            lambda th: loss(th, None)
        ),
        "forward-mode gradient (jacfwd)": jax.jit(jax.jacfwd(lambda th: loss(th, "forward"))),
        "reverse-mode gradient (grad)": jax.jit(jax.grad(lambda th: loss(th, "reverse"))),
    }
    rows, compiled = {}, {}
    for label, fn in fns.items():
        t0 = time.perf_counter()
        lowered = fn.trace(theta).lower()
        t1 = time.perf_counter()
        compiled[label] = lowered.compile()
        t2 = time.perf_counter()
        rows[label] = {"compile_s": t2 - t0, "jax_s": t1 - t0, "xla_compile_s": t2 - t1}
    warm = best_of_each(
        {label: lambda c=c: c(theta) for label, c in compiled.items()}, args.repeats
    )
    for label, t in warm.items():
        rows[label]["warm_s"] = t
    base = rows[f"loss (forward solve, {solver})"]["warm_s"]
    print(
        f"\n== grad: d tracking_mse_mm2 / d (scales of K_P, R_D), {args.config}, "
        f"best of {args.repeats}"
    )
    print(
        f"{'':38s} {'warm [s]':>10s} {'compile [s]':>12s} {'(JAX + XLA)':>14s} "
        f"{'x forward solve':>16s}"
    )
    for label, r in rows.items():
        r["ratio_vs_solve"] = r["warm_s"] / base
        split = f"{r['jax_s']:.1f} + {r['xla_compile_s']:.1f}"
        print(
            f"{label:38s} {r['warm_s']:10.3f} {r['compile_s']:12.1f} {split:>14s} "
            f"{r['ratio_vs_solve']:15.2f}x"
        )
    return rows


def _kp_sweep(cfg, kps, devices, bump):
    """The first (compiling) sweep of `cfg` over K_P = `kps` [N/m] on `devices`, and a call
    that sweeps again, warm: each call new values, K_P (1 + 1e-6 next(bump)), through the
    same compiled chunk."""
    from ._sweep import sweep

    first = sweep(cfg, {"controller.kp": kps}, devices=devices)
    again = lambda: (
        sweep(cfg, {"controller.kp": kps * (1 + 1e-6 * next(bump))}, devices=devices).table
    )
    return first, again


def bench_sweep(args) -> dict:
    """Warm sweeps of 64 and 256 members over K_P (one compiled chunk per size) on one
    device and on all of them, and a Python loop over `simulate` (on one device), with
    Kvaerno5 and with Rodas4, next to the SciPy reference, in sims/s; each
    solver's sweeps and loop are timed in rounds (`best_of_each`)."""
    import numpy as np

    from ._config import set_param
    from ._solve import _solve_jit
    from ._sweep import _compiled

    base = load_config(args.config, ["sim.energy=false"])
    kp = float(np.exp(np.mean(np.log(base.params.controller.kp))))  # one per MTU: geo. mean
    all_devices = tuple(jax.devices())
    device_sets = dict.fromkeys((all_devices[:1], all_devices))
    rows = {}
    bump = itertools.count(1)  # every warm sweep gets new values: they never recompile
    for solver in ("kvaerno5", "rodas4"):
        chosen = [f"solver.name={solver}"] + ["solver.root_finder=newton"] * (solver == "rodas4")
        cfg = load_config(args.config, ["sim.energy=false", *chosen])
        timed = {}  # label -> (members, call), timed in rounds below
        for devices in device_sets:
            for n in (64, 256):
                kps = np.geomspace(kp / 3, kp * 3, n)
                first, again = _kp_sweep(cfg, kps, devices, bump)
                exes = _compiled(
                    cfg, ("controller.kp",), False, devices, first.summary["chunk_per_device"]
                )[0]
                mem = next(iter(exes.values())).memory_analysis()  # per device
                steps = first.table["steps"]
                label = f"sweep {solver}, {len(devices)} dev, {n} members"
                rows[label] = {
                    "devices": len(devices),
                    "compile_s": first.summary["compile_s"],
                    "steps_min": int(steps.min()),
                    "steps_max": int(steps.max()),
                    "failures": first.summary["failures"],
                    "peak_rss_mb": first.summary["peak_memory_mb"],
                    "xla_temp_mb": getattr(mem, "temp_size_in_bytes", 0) / 2**20 if mem else None,
                }
                timed[label] = n, again
        loop_n = 32  # ~1-3 s a pass: shorter passes swing 2x with this VM's load
        compiled = _solve_jit.lower(cfg.params, cfg.options, False).compile()
        params = [
            set_param(cfg.params, "controller.kp", k) for k in np.geomspace(kp / 3, kp * 3, loop_n)
        ]
        jax.block_until_ready(compiled(params[0], cfg.options, False))
        label = f"Python loop, {solver} ({loop_n})"
        rows[label] = {}
        timed[label] = loop_n, lambda: [compiled(p, cfg.options, False) for p in params]
        warm = best_of_each({k: call for k, (_, call) in timed.items()}, max(2, args.repeats // 2))
        for label, (n, _) in timed.items():
            rows[label].update(sims_per_s=n / warm[label], warm_s=warm[label])
    if not args.skip_reference:
        for method, t in reference_times(args.config, base.options, 1).items():
            rows[f"SciPy reference ({method})"] = {"sims_per_s": 1 / t, "warm_s": t}
    print(
        f"\n== sweep: K_P over [{kp / 3:g}, {kp * 3:g}] N/m, {args.config}, "
        f"on 1 and {len(all_devices)} {all_devices[0].platform} device(s)"
    )
    print(
        f"{'':38s} {'sims/s':>8s} {'wall [s]':>9s} {'compile [s]':>12s} {'steps':>11s} "
        f"{'process peak RSS [MB]':>22s}"
    )
    for label, r in rows.items():
        steps = f"{r['steps_min']}-{r['steps_max']}" if "steps_min" in r else "-"
        comp = f"{r['compile_s']:.1f}" if "compile_s" in r else "-"
        rss = f"{r['peak_rss_mb']:.0f}" if "peak_rss_mb" in r else "-"
        print(
            f"{label:38s} {r['sims_per_s']:8.2f} {r['warm_s']:9.2f} {comp:>12s} {steps:>11s} "
            f"{rss:>22s}"
        )
    for solver in ("kvaerno5", "rodas4"):
        for devices in device_sets:
            tag = f"sweep {solver}, {len(devices)} dev,"
            best = max(r["sims_per_s"] for k, r in rows.items() if k.startswith(tag))
            for label, r in rows.items():
                if not label.startswith("sweep"):
                    r.setdefault("sweep_speedup", {})[f"{solver}, {len(devices)} dev"] = (
                        best / r["sims_per_s"]
                    )
                    print(
                        f"best {solver} sweep on {len(devices)} device(s) vs {label}: "
                        f"{best / r['sims_per_s']:.1f}x"
                    )
    return rows


LSODA_KP = (2e3, 2e4, 256)  # bench lsoda's sweep: K_P [N/m], log spaced
LSODA_KP_CHAIN_MAX = 1e4  # its top on a chain: the finger runs out of steps at K_P = 2e4
LSODA_LOOP_EVERY = 4  # numbalsoda's serial loop times every 4th member, scaled to all
LSODA_TIGHT = {"rtol": 1e-10, "atol": 1e-13, "method": "Radau"}  # the COM errors' yardstick
# Factors on the config's rtol and atol tried, loosest first, for jaxphal at numbalsoda's
# accuracy (the first whose COM error is at most numbalsoda's at the config's tolerances).
LSODA_LOOSER = (16.0, 8.0, 4.0, 2.0)


def _lsoda_skipped(args) -> str | None:
    """Why bench lsoda cannot run here, or None."""
    missing = [m for m in ("numba", "numbalsoda") if importlib.util.find_spec(m) is None]
    if missing:
        return (
            f"{' and '.join(missing)} not installed: pip install 'jaxphal[lsoda]' "
            "(numbalsoda builds from source: gfortran, cmake)"
        )
    if args.skip_reference:
        return "--skip-reference (it times the reference's right-hand side)"
    return None


def bench_lsoda(args) -> dict:
    """jaxphal next to what a researcher who needs no gradients could write: the test
    suite's reference right-hand side in numba (tests/reference_numba.py) under
    numbalsoda's LSODA (compiled; finite-difference Jacobian), at the config's
    tolerances. One warm solve each (timed in rounds), with its max real-COM error [mm]
    over the segments against the SciPy reference at `LSODA_TIGHT` (on a chain, where
    that takes tens of minutes, against numbalsoda at its tolerances); a 256-member K_P
    sweep (`LSODA_KP`, one device; jaxphal with the config's solver, Rodas4 by default)
    against numbalsoda in a serial Python loop (every `LSODA_LOOP_EVERY`-th member, its
    rate taken as the whole loop's), in sims/s. Both again with jaxphal at numbalsoda's
    accuracy: the config's tolerances times the loosest `LSODA_LOOSER` factor whose COM
    error is at most numbalsoda's (the issue's "same or better accuracy").
    Skipped, with a line saying why, without numba and numbalsoda (the `lsoda` extra)."""
    import numpy as np

    from . import simulate
    from ._config import case_path
    from ._solve import resolved, solve

    why = _lsoda_skipped(args)
    if why:
        print(f"\n== lsoda: skipped: {why}")
        return {"skipped": why}
    ref, nb = _reference_module(), _reference_module("reference_numba")
    extra = {m: importlib.metadata.version(m) for m in ("numba", "numbalsoda")}
    cfg = load_config(args.config, ["sim.energy=false"])
    opts = cfg.options
    solver = resolved(opts, differentiated=False).solver  # Rodas4 unless the config names one
    ours = f"jaxphal {solver} (simulate)"
    try:
        P = ref.load(case_path(args.config))
    except (ValueError, NotImplementedError) as err:
        raise ConfigError(f"bench lsoda: {args.config}: {err}") from None
    p = nb.pack(P)
    saves = np.linspace(0.0, P.t_end, int(round(P.t_end / P.save_dt)) + 1)
    rtol, atol = LSODA_TIGHT["rtol"], LSODA_TIGHT["atol"]
    if P.N == 1:
        tight_com = ref.simulate(P, **LSODA_TIGHT)["real_com"]
        yardstick = f"the SciPy reference ({LSODA_TIGHT['method']}"
        yardstick += f", rtol = {rtol:g}, atol = {atol:g})"
    else:  # SciPy's Radau would take tens of minutes on a chain
        tight_com = nb.simulate(p, rtol, atol, saves, mxstep=10**7)[0][:, nb.real_com(p)]
        yardstick = f"numbalsoda at rtol = {rtol:g}, atol = {atol:g}"
    com = lambda y: 1e3 * float(np.max(np.abs(np.asarray(y) - tight_com)))  # [mm], all segments

    traj = simulate(cfg)  # compiled (or loaded from the cache) here, not timed
    Y, nfev = nb.simulate(p, opts.rtol, opts.atol, saves)  # numba compiles here
    lsoda = "numbalsoda LSODA (numba cfunc)"
    rows = {
        ours: {"steps": int(traj.stats.num_steps), "com_error_mm": com(traj.real_com)},
        lsoda: {"rhs_calls": nfev, "com_error_mm": com(Y[:, nb.real_com(p)])},
    }
    for factor in LSODA_LOOSER:  # each a compile (tolerances are static)
        tol = [f"solver.rtol={opts.rtol * factor!r}", f"solver.atol={opts.atol * factor!r}"]
        loose = load_config(args.config, ["sim.energy=false", *tol])
        traj = simulate(loose)
        if com(traj.real_com) <= rows[lsoda]["com_error_mm"]:
            break
    else:
        loose, factor = cfg, 1.0
        traj = simulate(cfg)
    matched = f"jaxphal {solver}, rtol x {factor:g}"
    rows[matched] = {
        "steps": int(traj.stats.num_steps),
        "com_error_mm": com(traj.real_com),
        "rtol": loose.options.rtol,
        "atol": loose.options.atol,
    }
    # numbalsoda returns the states at the saves; simulate also derives ~25 signals
    # (forces, tips, paths, ...) at each. The same solve returning its states only:
    states = jax.jit(lambda q: solve(q, loose.options, throw=False).state)
    states_only = "  the same, states only"
    rows[states_only] = dict(rows[matched])
    jax.block_until_ready(states(loose.params))
    warm = best_of_each(
        {
            ours: lambda: simulate(cfg),
            lsoda: lambda: nb.simulate(p, opts.rtol, opts.atol, saves),
            matched: lambda: simulate(loose),
            states_only: lambda: states(loose.params),
        },
        args.repeats,
    )
    for label, t in warm.items():
        rows[label]["warm_s"] = t
    base = rows[lsoda]["warm_s"]
    print(
        f"\n== lsoda: {args.config}, t_end = {opts.t_end:g} s, rtol = {opts.rtol:g}, "
        f"atol = {opts.atol:g}, {len(saves)} saves, best of {args.repeats}; COM error "
        f"vs {yardstick}; " + ", ".join(f"{m} {v}" for m, v in extra.items())
    )
    print(
        f"{'':38s} {'warm [s]':>10s} {'steps / calls':>14s} {'COM error [mm]':>15s} {'x lsoda':>8s}"
    )
    for label, r in rows.items():
        r["ratio_vs_lsoda"] = r["warm_s"] / base
        calls = f"{r['steps']} steps" if "steps" in r else f"{r['rhs_calls']} rhs"
        print(
            f"{label:38s} {r['warm_s']:10.3f} {calls:>14s} {r['com_error_mm']:15.2e} "
            f"{r['ratio_vs_lsoda']:7.2f}x"
        )

    low, high, count = LSODA_KP
    kps = np.geomspace(low, high if P.N == 1 else LSODA_KP_CHAIN_MAX, count)
    devices = tuple(jax.devices())[:1]
    bump = itertools.count(1)
    sweeps = {  # label: (first sweep, warm sweep)
        f"jaxphal sweep {solver}, 1 dev, {len(kps)} members": _kp_sweep(cfg, kps, devices, bump),
        f"  the same, rtol x {factor:g}": _kp_sweep(loose, kps, devices, bump),
    }
    loop = kps[::LSODA_LOOP_EVERY]
    members = [p.copy() for _ in loop]
    for q, k in zip(members, loop):
        q[nb.kp_slots(q)] = k
    loop_label = f"numbalsoda loop ({len(loop)} of {len(kps)}: every {LSODA_LOOP_EVERY}th)"
    warm = best_of_each(
        {
            **{label: again for label, (_, again) in sweeps.items()},
            loop_label: lambda: [nb.simulate(q, opts.rtol, opts.atol, saves) for q in members],
        },
        max(2, args.repeats // 2),
    )
    for label, (first, _) in sweeps.items():
        rows[label] = {
            "sims_per_s": len(kps) / warm[label],
            "warm_s": warm[label],
            "compile_s": first.summary["compile_s"],
            "failures": first.summary["failures"],
        }
    rows[loop_label] = {"sims_per_s": len(loop) / warm[loop_label], "warm_s": warm[loop_label]}
    print(
        f"\n== lsoda sweep: K_P over [{kps[0]:g}, {kps[-1]:g}] N/m, {len(kps)} members, "
        f"one {devices[0].platform} device, best of {max(2, args.repeats // 2)}"
    )
    print(f"{'':52s} {'sims/s':>8s} {'wall [s]':>9s} {'compile [s]':>12s}")
    for label in (*sweeps, loop_label):
        r = rows[label]
        comp = f"{r['compile_s']:.1f}" if "compile_s" in r else "-"
        print(f"{label:52s} {r['sims_per_s']:8.2f} {r['warm_s']:9.2f} {comp:>12s}")
    speedups = [rows[label]["sims_per_s"] / rows[loop_label]["sims_per_s"] for label in sweeps]
    rows.update(
        sweep_speedup_vs_lsoda_loop=speedups[0],
        matched_sweep_speedup_vs_lsoda_loop=speedups[1],
        versions=extra,
    )
    print(
        f"jaxphal / numbalsoda, one solve: {rows[ours]['ratio_vs_lsoda']:.2f}x at the same "
        f"tolerances, {rows[matched]['ratio_vs_lsoda']:.2f}x at its accuracy, "
        f"{rows[states_only]['ratio_vs_lsoda']:.2f}x returning the states only (target: <= "
        f"1.5x); jaxphal sweep vs numbalsoda loop: {speedups[0]:.2f}x and {speedups[1]:.2f}x "
        "(target: >= 3x)"
    )
    return rows


GAIN_GRID = {"controller.kp": (1e3, 3e4, 8), "controller.rd": (1.0, 100.0, 5)}  # log spaced


def bench_gains(args) -> dict:
    """The gain range of every paper case: the full-factorial K_P x R_D grid `GAIN_GRID`
    at the default tolerances (max_steps 2e5), swept in one pass (every member held until
    the slowest ends) and with the slow members re-run; steps per member (median, max)
    and single-solve times of the paper's gains, the median member and the slowest."""
    import numpy as np

    from ._config import set_param
    from ._solve import compiled_solve
    from ._sweep import sweep

    grid = {k: np.geomspace(*v) for k, v in GAIN_GRID.items()}
    rows = {}
    for case in ("flexion", "adduction", "circumduction"):
        cfg = load_config(case, ["sim.energy=false", "solver.max_steps=200000"])
        row = {}
        for label, rerun in (("one pass", False), ("slow re-run", True)):
            r = sweep(cfg, grid, rerun_slow=rerun)
            row[f"sweep_s ({label})"] = r.summary["wall_s"]
        steps, status = r.table["steps"], r.table["status"]
        order = np.argsort(steps)
        solve = compiled_solve(cfg)
        members = {"paper gains": cfg.params}
        for name, i in (("median member", order[len(order) // 2]), ("slowest member", order[-1])):
            p = cfg.params
            for path in grid:
                p = set_param(p, path, float(r.table[path][i]))
            members[
                f"{name} (K_P {r.table['controller.kp'][i]:.3g}, R_D "
                f"{r.table['controller.rd'][i]:.3g})"
            ] = p
        for name, p in members.items():
            traj = solve(p)
            row[f"{name}: steps"] = int(traj.stats.num_steps)
            row[f"{name}: solve_s"] = best_of(lambda p=p: solve(p), min(args.repeats, 2))
        row.update(
            members=len(steps),
            ok=int(np.sum(status == "ok")),
            steps_median=float(np.median(steps)),
            steps_max=int(steps.max()),
            rerun_members=r.summary["rerun_members"],
            table={k: np.asarray(v).tolist() for k, v in r.table.items()},
        )
        rows[case] = row
        kps, rds = grid["controller.kp"], grid["controller.rd"]
        print(f"\nsteps per member, {case} (* : not ok), K_P down, R_D across")
        print("K_P \\ R_D " + "".join(f"{v:>9.3g}" for v in rds))
        for i, kp in enumerate(kps):
            cells = [
                f"{steps[i * len(rds) + j]}{'*' if status[i * len(rds) + j] != 'ok' else ''}"
                for j in range(len(rds))
            ]
            print(f"{kp:10.3g} " + "".join(f"{c:>9s}" for c in cells))
        print(
            f"gain range, {case}: {row['ok']}/{row['members']} ok, steps per member median "
            f"{row['steps_median']:.0f}, max {row['steps_max']} "
            f"({row['rerun_members']} re-run)"
        )
        for k, v in row.items():
            if ":" in k or k.startswith("sweep_s"):
                print(f"  {k:60s} {v:10.3f}" if isinstance(v, float) else f"  {k:60s} {v:10d}")
    return rows


def bench_finger(args) -> dict:
    """`simulate`'s table for the index finger's 30 s grasp (docs/model.md Sec. 11):
    three segments, six MTUs with via points; with its state size, next to the SciPy
    reference with an implicit method and its Jacobian (BDF, Radau: ~1 and ~2 minutes;
    LSODA's finite-difference Jacobian makes it far slower on 159 states), run once."""
    import argparse

    from jax.flatten_util import ravel_pytree

    from ._dynamics import initial_state

    cfg = load_config("finger")
    size = int(ravel_pytree(initial_state(cfg.params, energy=False))[0].size)
    print(f"\n== finger: {cfg.params.n_segment} segments, {cfg.params.n_mtu} MTUs, {size} states")
    finger = argparse.Namespace(**{**vars(args), "config": "finger"})
    rows = bench_simulate(finger, reference=("BDF", "Radau"), reference_repeats=1)
    rows["state_size"] = size
    return rows


_TRACE_CAP = 1_000_000  # events a Perfetto trace of JAX's profiler keeps


def op_times(trace_dir) -> dict[str, tuple[float, int]]:
    """{kind: (self time [s], count)} of what ran inside compiled XLA:CPU programs in
    the newest trace under `trace_dir` (`jax.profiler.trace(trace_dir,
    create_perfetto_trace=True)`), largest first. An XLA op's kind is its HLO
    instruction's name less its number (`lu`, `triangular_solve`, `while`, `copy`,
    `ynn_fusion`: dots in YNNPACK, `loop_fusion`, ...); `runtime` is the rest: the
    executor's and PjRt's own time. A `while` counts its own overhead, not its body's
    ops. Profiling costs ~1 us per op: compare kinds within one trace, not its times
    with an unprofiled run. A trace keeps its first 1M events (a warning says when it
    is full)."""
    paths = sorted(Path(trace_dir).glob("plugins/profile/*/perfetto_trace.json.gz"))
    if not paths:
        return {}
    events = [e for e in json.load(gzip.open(paths[-1]))["traceEvents"] if e.get("ph") == "X"]
    if len(events) >= _TRACE_CAP:
        warnings.warn(
            f"{paths[-1]}: the trace is cut at {_TRACE_CAP:,} events, so these are the first "
            "ones' times: profile fewer runs",
            stacklevel=2,
        )
    events = [e for e in events if not e["name"].endswith("(wait for completion)")]
    events.sort(key=lambda e: (e["pid"], e["tid"], e["ts"], -e["dur"]))
    times, counts = collections.Counter(), collections.Counter()
    stack, thread = [], None  # (event, inside a program, kind)
    for e in events:
        if (e["pid"], e["tid"]) != thread:
            stack, thread = [], (e["pid"], e["tid"])
        while stack and stack[-1][0]["ts"] + stack[-1][0]["dur"] <= e["ts"]:
            stack.pop()
        name = e["name"]
        root = name.startswith(("ThunkExecutor::Execute", "CommonPjRtLoadedExecutable::Execute"))
        inside = root or bool(stack and stack[-1][1])
        if stack and stack[-1][1]:
            times[stack[-1][2]] -= e["dur"]
        op = re.sub(r"^end: |\.\d+$", "", name)
        kind = op if re.fullmatch(r"[a-z][a-z0-9_\-]*", op) else "runtime"  # HLO names
        if inside:
            times[kind] += e["dur"]
            counts[kind] += not name.startswith("end: ")
        stack.append((e, inside, kind))
    return {k: (t * 1e-6, counts[k]) for k, t in times.most_common()}


def _print_op_times(name: str, trace_dir) -> dict:
    times = op_times(trace_dir)
    total = sum(t for t, _ in times.values())
    if not total:
        print(f"\n== {name}: no compiled program ran in this process")
        return times
    print(f"\n== {name}: time in compiled programs by kind of XLA op (profiled: {total:.3f} s)")
    for kind, (t, n) in itertools.islice(times.items(), 12):
        print(f"  {kind:40s} {t:9.4f} s {100 * t / total:5.1f} % {n:9d} ops")
    return times


SECTIONS = {
    "startup": bench_startup,
    "simulate": bench_simulate,
    "finger": bench_finger,
    "grad": bench_grad,
    "sweep": bench_sweep,
    "lsoda": bench_lsoda,
    "gains": bench_gains,
}
SLOW = ("gains",)  # minutes: only with --only


def main(args, sections=SECTIONS) -> int:
    """Run the sections named by `args.only` (default: all of `sections`)."""
    only = args.only.split(",") if args.only else [s for s in sections if s not in SLOW]
    unknown = [s for s in only if s not in sections]
    if unknown:
        raise ConfigError(f"--only: unknown section {unknown[0]!r}; expected {', '.join(sections)}")
    report = {"versions": versions(), "device": str(jax.devices()[0])}
    for name in only:
        if getattr(args, "profile", None) is None:
            report[name] = sections[name](args)
            continue
        trace_dir = Path(args.profile) / name
        options = jax.profiler.ProfileOptions()
        options.python_tracer_level = 0  # XLA's ops only: the trace keeps 1M events
        trace = jax.profiler.trace(trace_dir, create_perfetto_trace=True, profiler_options=options)
        with trace:
            report[name] = sections[name](args)
        report.setdefault("op_times", {})[name] = _print_op_times(name, trace_dir)
    if args.json:
        from .files import write_json

        write_json(args.json, report)
    return 0
