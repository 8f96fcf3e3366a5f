"""Parameter sweeps: vmapped, chunked, resumable, split over every JAX device.

Members are evaluated in chunks. Every device gets the same number of members of each
chunk and runs them as one jit-compiled, vmapped call, compiled for that device; the
devices run at once, each its own solver loop (one CPU device by default, N under
`JAX_NUM_CPU_DEVICES=N` or `jaxphal sweep --cpu-devices N`, every GPU, and every host after
`jax.distributed.initialize()`, each process feeding its own devices and the metrics
all-gathered). A member's numbers do not depend on how many devices share the work.
Why not one SPMD program over a sharded batch: every iteration of the solver's
`while_loop`s then ends in a cross-device all-reduce of the loop condition, which made
a 2-device CPU sweep 4x slower than one device here (and hang with more devices than
cores).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import resource
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import SingleDeviceSharding

from . import _metrics
from ._config import ConfigError, check_value, check_values, get_param, set_param, to_dict
from ._params import Config
from ._solve import RESULTS, solve, status_name
from .files import csv_text


# ------------------------------------------------------------------ grid specs
def parse_grid(text: str) -> tuple[str, np.ndarray]:
    """'path=start:stop:count[:log]' (inclusive, evenly or log spaced) or 'path=a,b,c'."""
    path, sep, spec = text.partition("=")
    path, spec = path.strip(), spec.strip()
    if not sep or not spec:
        raise ConfigError(f"--grid {text!r}: expected path=start:stop:count[:log] or path=a,b,c")
    bad = ConfigError(f"--grid {path}: {spec!r} is not start:stop:count[:log] or a list of numbers")
    parts = spec.split(":")
    log = len(parts) == 4 and parts[-1] == "log"
    try:
        if len(parts) == 1:
            values = np.array([float(v) for v in spec.split(",")])
        elif len(parts) == 3 + log:
            start, stop, count = float(parts[0]), float(parts[1]), int(parts[2])
        else:
            raise bad
    except ValueError:
        raise bad from None
    if len(parts) > 1:
        if count < 1:
            raise ConfigError(f"--grid {path}: empty range (count {count})")
        if log and (start <= 0 or stop <= 0):
            raise ConfigError(f"--grid {path}: log spacing needs start, stop > 0")
        values = np.geomspace(start, stop, count) if log else np.linspace(start, stop, count)
    if values.size == 0:
        raise ConfigError(f"--grid {path}: empty range")
    for v in dict.fromkeys(values.tolist()):  # the config's per-value check, e.g. mtu.kse > 0
        check_value(path, v)
    return path, values


def members(grid: Mapping[str, np.ndarray], zipped: bool = False) -> dict[str, np.ndarray]:
    """Member values per path: full factorial (last path fastest) or zipped."""
    paths = list(grid)
    arrays = [np.asarray(grid[p], dtype=float).ravel() for p in paths]
    if not paths:
        raise ConfigError("--grid: give at least one")
    if zipped:
        if len({a.size for a in arrays}) != 1:
            raise ConfigError("--zip: every --grid needs the same number of values")
        return dict(zip(paths, arrays))
    mesh = np.meshgrid(*arrays, indexing="ij")
    return {p: m.ravel() for p, m in zip(paths, mesh)}


# ------------------------------------------------------------------ the batched kernel
def member_metrics(traj) -> dict:
    """Scalar metrics of one member (see README: sweep columns)."""
    path_error = (
        {"tip_max_mm": _metrics.tip_max_mm(traj)}
        if traj.desired_tip is not None
        else {"angle_max_deg": _metrics.angle_max_deg(traj)}  # joint paths
    )
    out = {
        "tracking_mse_mm2": _metrics.tracking_mse_mm2(traj),
        "tracking_rms_mm": _metrics.tracking_rms_mm(traj),
        **path_error,
        "effort": _metrics.effort(traj),
        "steps": traj.stats.num_steps,
        "result": traj.stats.result._value,
    }
    peak, low = _metrics.peak_force(traj), _metrics.min_force(traj)
    for i in range(traj.f_se.shape[1]):
        out[f"f_se_peak_{i + 1}"] = peak[i]
        out[f"f_se_min_{i + 1}"] = low[i]
    return out


@functools.cache
def _kernel(options, names, keep: bool, batching: str):
    """jit(vmap(member)); cached, so a new grid or new values never retrace."""

    def one(params, values):
        for name, value in zip(names, values):
            params = set_param(params, name, value)
        traj = solve(params, options, throw=False, batching=batching)
        return member_metrics(traj), (traj if keep else None)

    return jax.jit(jax.vmap(one, in_axes=(None, 0)))


def _compiled(config: Config, names: tuple, keep: bool, devices: tuple, per_device: int):
    """({device: executable} for this process's devices, compile seconds): compiled ahead
    of time per options, swept parameters, chunk size and parameter shapes, through the
    cache (`jaxphal.cache`), so new values never recompile and a repeat run loads them.
    On CPU the stage solves are vectorised across the batch, and several CPU devices in
    one process factorise member by member (they share its thread pool); see
    `jaxphal._linalg`."""
    from . import cache

    local = [d for d in devices if d.process_index == jax.process_index()]
    batching = (
        "vmap" if devices[0].platform != "cpu" else "cpu-memberwise" if len(local) > 1 else "cpu"
    )
    kernel = _kernel(config.options, names, keep, batching)
    t0 = time.perf_counter()
    exes = {}
    for d in local:
        on = SingleDeviceSharding(d)
        spec = jax.tree_util.tree_map(
            lambda x, on=on: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=on), config.params
        )
        block = jax.ShapeDtypeStruct((per_device, len(names)), jnp.float64, sharding=on)
        exes[d] = cache.compiled(
            "sweep", kernel, (spec, block), static=(config.options, names, keep, batching)
        )
    return exes, time.perf_counter() - t0


def _run_chunk(exes: dict, params: dict, block: np.ndarray, devices: list, per_device: int):
    """Every device of this process runs its `per_device` rows of `block`, all at once (one
    dispatching thread per device: the CPU client runs a call on its caller's thread);
    returns all rows as NumPy, gathered across processes when there are several."""

    def run(i, d):
        rows = jax.device_put(block[i * per_device : (i + 1) * per_device], d)
        return jax.tree_util.tree_map(np.asarray, exes[d](params[d], rows))

    jobs = [(i, d) for i, d in enumerate(devices) if d in exes]
    with ThreadPoolExecutor(len(jobs)) as pool:
        parts = list(pool.map(lambda job: run(*job), jobs))
    local = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(local, tiled=True)
    return local


# ------------------------------------------------------------------ sweep
_FIRST_PASS = (2000, 20_000)  # bounds of the steps every member gets before a re-run


@dataclasses.dataclass
class SweepResult:
    """`table`: column -> 1-D NumPy array (one row per member, grid order);
    `trajectories`: batched `Trajectory` (leading axis = member) if kept; `summary`."""

    table: dict[str, np.ndarray]
    trajectories: object | None
    summary: dict


def _fingerprint(config: Config, grid: dict[str, np.ndarray], zipped: bool, size: int) -> str:
    blob = json.dumps(
        {
            "config": to_dict(config),
            "grid": {k: v.tolist() for k, v in grid.items()},
            "zip": zipped,
            "members_per_call": size,
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def chunk_per_device(config: Config, n: int, devices, chunk: int | None = None) -> int:
    """Members per device per compiled call of a sweep of `n` members: `chunk`, or by
    default all at once, but on CPU devices a chain's members one at a time (measured on
    the finger's 159 states: vmapped, its Jacobians and LUs cost more per member than one
    solve does; docs/performance.md, "Sweep throughput")."""
    if chunk is None and devices[0].platform == "cpu" and config.params.n_segment > 1:
        return 1
    return math.ceil(n / len(devices)) if chunk is None else chunk


def sweep(
    config: Config,
    grid: Mapping[str, np.ndarray],
    *,
    zipped: bool = False,
    chunk: int | None = None,
    keep_trajectories: bool = False,
    out: str | Path | None = None,
    resume: bool = False,
    progress: bool = False,
    devices=None,
    budget_s: float | None = None,
    rerun_slow: bool = True,
) -> SweepResult:
    """Run `config` for every member of `grid` ({dotted path: 1-D values}).

    Every grid value gets the config's checks (`jaxphal._config.check_values`: e.g.
    ``mtu.kse: must be > 0, got -100000.0``) before anything compiles or is written.

    Members are vmapped in chunks of `chunk` per device (default: `chunk_per_device`,
    all members in one chunk, rounded up to a multiple of the device count, but a chain's
    one at a time on CPU devices). A member whose solve fails is
    marked in the `status` column; the others complete. With `out`, every finished
    chunk is written to `out/chunks/` at once and `out/results.csv` is rebuilt, so
    `resume=True` picks up where an interrupted sweep stopped.

    Slow members do not hold the others (a vmapped call steps until its slowest member
    ends): with `rerun_slow` and `max_steps` >= 8000, every member first gets
    `max_steps // 8` steps, within [2000, 20000] (several times what the paper's cases
    need), and the members that spend them are re-run together with the full `max_steps`
    after the first pass (`summary["rerun_members"]`; a second compile, made only when
    needed). With `budget_s` (one process), no chunk starts once that many seconds of
    solving have passed (`chunk` sets the granularity): finished members are kept, the
    others get the status `not_run`, and `resume=True` completes the sweep later.
    """
    from tqdm import tqdm

    from .files import write_atomic, write_json

    grid = {p: np.asarray(v, dtype=float).ravel() for p, v in grid.items()}
    names = tuple(grid)
    for name in names:  # a ConfigError naming the parameter, before anything compiles
        shape = jnp.shape(get_param(config.params, name))
        if shape:
            raise ConfigError(
                f"--grid {name}: {name} has shape {shape}; sweep one entry, "
                f"e.g. {name}[{','.join('0' * len(shape))}]"
            )
        check_values(config, name, grid[name])  # every value, as a TOML value is checked
    values = members(grid, zipped)
    n = len(next(iter(values.values())))
    devices = list(jax.devices()) if devices is None else list(devices)
    devices.sort(key=lambda d: d.process_index)  # rows are gathered in process order
    n_dev = len(devices)
    per_device = chunk_per_device(config, n, devices, chunk)
    if per_device < 1:
        raise ConfigError(f"--chunk: must be >= 1, got {per_device}")
    size = per_device * n_dev  # members per call
    if keep_trajectories and resume:
        raise ConfigError("--resume: trajectories are not kept on disk; resume without them")
    # The metrics need no energy ledger; dropping it shrinks every solve by 14 states.
    config = dataclasses.replace(
        config,
        options=dataclasses.replace(
            config.options, energy=keep_trajectories and config.options.energy
        ),
    )
    writer = out is not None and jax.process_index() == 0
    matrix = np.stack([values[p] for p in grid], axis=1)  # (n, n_paths)
    n_chunks = math.ceil(n / size)
    if budget_s is not None and not budget_s > 0:
        raise ConfigError(f"--budget: must be > 0 seconds, got {budget_s}")
    if budget_s is not None and jax.process_count() > 1:  # their clocks would disagree
        raise ConfigError("--budget: not with several processes; use --resume in chunks")
    chunk_dir = None
    if out is not None:
        out = Path(out)
        chunk_dir = out / "chunks"
        manifest = out / "sweep.json"
        fp = _fingerprint(config, grid, zipped, size)
        if resume and manifest.exists():
            old = json.loads(manifest.read_text())
            if old.get("fingerprint") != fp:
                raise ConfigError(
                    f"--resume: {out} holds a different sweep (config, grid, "
                    "--chunk or device count changed)"
                )
        elif resume and chunk_dir.exists() and any(chunk_dir.iterdir()):
            raise ConfigError(f"--resume: {out}/sweep.json is missing; cannot match the chunks")
        elif not resume and chunk_dir.exists() and any(chunk_dir.iterdir()):
            raise ConfigError(
                f"--out {out}: holds an earlier sweep; pass --resume or use a new directory"
            )
        if writer:
            chunk_dir.mkdir(parents=True, exist_ok=True)
            write_json(
                manifest,
                {
                    "fingerprint": fp,
                    "members": n,
                    "zip": zipped,
                    "chunk_per_device": per_device,
                    "devices": n_dev,
                    "grid": {k: v.tolist() for k, v in grid.items()},
                },
            )
    max_steps = config.options.max_steps
    first = min(max(_FIRST_PASS[0], max_steps // 8), _FIRST_PASS[1])
    if not rerun_slow or max_steps < 4 * _FIRST_PASS[0]:
        first = max_steps
    passes = {first: None, max_steps: None}  # step budget -> executables, compiled on use
    compile_s = 0.0

    def executables(steps):
        nonlocal compile_s
        if passes[steps] is None:
            budgeted = dataclasses.replace(
                config, options=dataclasses.replace(config.options, max_steps=steps)
            )
            exes, seconds = _compiled(
                budgeted, names, keep_trajectories, tuple(devices), per_device
            )
            passes[steps], compile_s = exes, compile_s + seconds
        return passes[steps]

    params = {
        d: jax.device_put(config.params, d)
        for d in devices
        if d.process_index == jax.process_index()
    }
    executables(first)
    compile_first = compile_s
    metrics: dict[str, np.ndarray] = {}  # column -> (n,), filled as members finish
    done = np.zeros(n, bool)
    trajs = [None] * n
    t0 = time.perf_counter()
    computed = 0

    def run(members, steps, path):
        """Solve `members` (indices, at most `size`) with a budget of `steps` steps, or
        load them from `path` on resume; store their rows (and the chunk file)."""
        nonlocal computed
        if resume and path is not None and path.exists():
            with np.load(path) as f:
                rows = {name: f[name] for name in f.files}
        else:
            block = matrix[members]
            if len(members) < size:  # pad the last chunk with copies of its last member
                block = np.concatenate([block, np.repeat(block[-1:], size - len(members), 0)])
            rows, traj = _run_chunk(executables(steps), params, block, devices, per_device)
            rows = {name: v[: len(members)] for name, v in rows.items()}
            computed += len(members)
            if keep_trajectories:
                for j, i in enumerate(members):
                    trajs[i] = jax.tree_util.tree_map(lambda x, j=j: x[j], traj)
            if writer:
                import io

                buf = io.BytesIO()
                np.savez(buf, **rows)
                write_atomic(path, buf.getvalue())
        for name, v in rows.items():
            metrics.setdefault(name, np.zeros(n, v.dtype))[members] = v
        done[members] = True
        if writer:
            write_atomic(out / "results.csv", _results_csv(grid, values, metrics, done))

    def spent() -> bool:
        return budget_s is not None and time.perf_counter() - t0 >= budget_s

    bar = tqdm(total=n, desc="sweep", unit="member", disable=not progress)
    for k in range(n_chunks):
        if spent():
            break
        members_k = np.arange(k * size, min((k + 1) * size, n))
        run(members_k, first, chunk_dir / f"chunk_{k:05d}.npz" if chunk_dir else None)
        bar.update(len(members_k))
    rerun = np.zeros(0, int)
    if first < max_steps and done.any():  # the members that spent the first budget
        rerun = np.nonzero(done & (metrics["result"] == int(RESULTS.max_steps_reached._value)))[0]
        for k in range(math.ceil(len(rerun) / size)):
            if spent():
                done[rerun[k * size :]] = False  # not finished: resume re-runs them
                break
            path = chunk_dir / f"rerun_{k:05d}.npz" if chunk_dir else None
            run(rerun[k * size : (k + 1) * size], max_steps, path)
    bar.close()
    wall = time.perf_counter() - t0 - (compile_s - compile_first)  # solving only
    table = _table(grid, values, metrics, done)
    if keep_trajectories and done.all():
        kept = [t for t in trajs if t is not None]
        trajectories = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *kept) if kept else None
    else:
        trajectories = None
    summary = {
        "members": n,
        "failures": int(np.sum((table["status"] != "ok") & done)),
        "not_run": int(np.sum(~done)),
        "wall_s": wall,
        "compile_s": compile_s,
        "computed_members": computed,
        "first_pass_steps": first,
        "rerun_members": len(rerun),
        "sims_per_s": computed / wall if computed and wall > 0 else None,
        "devices": [str(d) for d in devices],
        "chunk_per_device": per_device,
        "peak_memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    return SweepResult(table, trajectories, summary)


def _table(grid, values, metrics: dict, done: np.ndarray) -> dict[str, np.ndarray]:
    """Every member in grid order; the metrics of those not run are NaN (0 steps), their
    status `not_run`."""
    table = {p: values[p] for p in grid}
    n_mtu = sum(name.startswith("f_se_peak_") for name in metrics)
    order = ["tracking_mse_mm2", "tracking_rms_mm", "tip_max_mm", "angle_max_deg", "effort"]
    order += ["steps"]
    order += [f"f_se_{k}_{i}" for k in ("peak", "min") for i in range(1, n_mtu + 1)]
    for name in order:
        if name in metrics:
            col = metrics[name]
            table[name] = np.where(done, col, 0 if name == "steps" else np.nan)
    codes = metrics.get("result", np.zeros(len(done), int))
    table["status"] = np.array(
        [status_name(c) if d else "not_run" for c, d in zip(codes, done)], dtype=object
    )
    return table


def _results_csv(grid, values, metrics, done) -> str:
    table = _table(grid, values, metrics, done)
    return csv_text(list(table), zip(*table.values()))
