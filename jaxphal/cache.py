"""Compiled programs kept on disk, so that a repeat run loads its executable instead of
tracing and compiling it again (seconds instead of tens of seconds).

`compiled(name, fn, args, static)` returns `fn` (a `jax.jit` function) compiled for
`args`, from this process's memory, from the cache directory, or freshly compiled and
then stored. Executables are serialised with `jax.experimental.serialize_executable`
(the pinned JAX range) under ``$JAXPHAL_CACHE_DIR`` (default
``$XDG_CACHE_HOME/jaxphal``, i.e. ``~/.cache/jaxphal``; ``JAXPHAL_CACHE_DIR=off`` turns
the disk cache off). An entry's key covers everything that can change the program: its
name and static arguments (`static`, e.g. the solve `Options`), the tree structure,
shapes, dtypes and devices of its arguments, the versions of jaxphal (with a hash of its
source files, so an edited checkout never loads a stale program), JAX, jaxlib, diffrax,
equinox, lineax and optimistix, the backend, device kind and CPU features, the JAX and
XLA settings that change compilation, and equinox's error mode. An entry that fails to
load is deleted and compiled again. A program holding host callbacks (equinox's runtime
checks under the default ``EQX_ON_ERROR=raise``, a progress bar) cannot be serialised:
it is compiled as usual and kept in memory only. The CLI runs with ``EQX_ON_ERROR=nan``
(unless set), so its solves report failures through `Stats.result`, not callbacks.
Entries are pickles: the cache directory must be yours alone, like any cache of code.
"""

from __future__ import annotations

import copyreg
import functools
import hashlib
import importlib.util
import os
import pickle
import platform
import time
from importlib import metadata
from pathlib import Path

import jax

_FORMAT = 1  # bump when the entry layout changes
_MAX_BYTES = 2 * 2**30  # the directory is pruned, oldest first, beyond this
_PACKAGES = ("jax", "jaxlib", "diffrax", "equinox", "lineax", "optimistix", "numpy")
_MEMORY: dict[str, object] = {}


def cache_dir() -> Path | None:
    """The cache directory, or None when ``JAXPHAL_CACHE_DIR=off``."""
    env = os.environ.get("JAXPHAL_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "none") else Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxphal"


def _missing():
    import equinox._module._flatten as flatten  # the pinned equinox range

    return flatten.MISSING


def _pickle_equinox_missing() -> None:
    """equinox marks absent fields of a module's tree with one sentinel object, compared
    by identity; pickled as it is, it would come back as a copy and break unflattening."""
    import equinox._module._flatten as flatten

    copyreg.pickle(type(flatten.MISSING), lambda _: (_missing, ()))


@functools.cache
def _source_hash() -> str:
    """sha256 of every Python source file of jaxphal (with jaxphal.envs and .train)."""
    import jaxphal

    digest = hashlib.sha256()
    roots = [Path(p) for p in jaxphal.__path__]
    for sub in ("envs", "train"):  # beside jaxphal/ in a checkout, inside it in a wheel
        spec = importlib.util.find_spec(f"jaxphal.{sub}")
        roots += [Path(p) for p in spec.submodule_search_locations or ()]
    for root in roots:
        for file in sorted(root.rglob("*.py")):
            digest.update(str(file.relative_to(root)).encode())
            digest.update(file.read_bytes())
    return digest.hexdigest()


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return hashlib.sha256(line.encode()).hexdigest()[:16]
    except OSError:
        pass
    return platform.processor()


@functools.cache
def _environment() -> str:
    """What, besides the program itself, decides the executable (once per process)."""
    import jaxphal

    versions = []
    for pkg in _PACKAGES:
        try:
            versions.append(f"{pkg}={metadata.version(pkg)}")
        except metadata.PackageNotFoundError:
            versions.append(f"{pkg}=none")
    device = jax.devices()[0]
    return "|".join(
        [
            f"format={_FORMAT}",
            f"jaxphal={jaxphal.__version__}:{_source_hash()}",
            *versions,
            f"backend={device.platform}:{device.client.platform_version}",
            f"device={device.device_kind}:{len(jax.devices())}",
            f"machine={platform.machine()}",
            f"cpu={_cpu_flags()}",
            f"x64={jax.config.jax_enable_x64}",
            f"xla_flags={os.environ.get('XLA_FLAGS', '')}",
            f"eqx_on_error={os.environ.get('EQX_ON_ERROR', 'raise')}",
        ]
    )


def signature(args) -> str:
    """The tree structure, shapes, dtypes and devices of `args` (part of a cache key)."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    shapes = []
    for x in leaves:
        sharding = getattr(x, "sharding", None)
        devices = sorted(d.id for d in sharding.device_set) if sharding is not None else None
        shapes.append(f"{jax.numpy.shape(x)}:{jax.numpy.result_type(x)}:{devices}")
    return f"{tree}|{';'.join(shapes)}"


def key(name: str, args, static=()) -> str:
    """The cache key of program `name` with static arguments `static` for `args`."""
    blob = "\n".join([name, repr(static), signature(args), _environment()])
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def compiled(name: str, fn, args: tuple, static=(), timings: dict | None = None):
    """`fn` (a `jax.jit` function of `*args`, its static choices described by `static`)
    compiled for `args` (arrays or `jax.ShapeDtypeStruct`s). `timings`, if given,
    receives `source` ("memory", "disk" or "compiled") and the seconds spent in
    `trace` (JAX: tracing and lowering), `compile` (XLA) or `load`."""
    timings = {} if timings is None else timings
    k = key(name, args, static)
    if k in _MEMORY:
        timings.update(source="memory")
        return _MEMORY[k]
    directory = cache_dir()
    path = None if directory is None else directory / f"{name}-{k}.jaxexe"
    if path is not None and path.exists():
        t0 = time.perf_counter()
        exe = _load(path, _devices(args))
        if exe is not None:
            timings.update(source="disk", load=time.perf_counter() - t0)
            _MEMORY[k] = exe
            return exe
    t0 = time.perf_counter()
    lowered = fn.lower(*args)
    t1 = time.perf_counter()
    exe = lowered.compile()
    timings.update(source="compiled", trace=t1 - t0, compile=time.perf_counter() - t1)
    _MEMORY[k] = exe
    if path is not None:
        _store(path, exe)
    return exe


def _prepare_lapack() -> None:
    """Load jaxlib's LAPACK kernels, as lowering an LU does: a loaded executable calls
    them without lowering anything, and on CPU they are null until then (a segfault)."""
    import numpy as np
    from jaxlib import lapack  # the pinned jaxlib range

    lapack.prepare_lapack_call("getrf_ffi", np.dtype(np.float64))


def _devices(args) -> list:
    """The devices a program for `args` runs on: those of their shardings, else the
    default device (where `jax.jit` places uncommitted arguments)."""
    found = {
        d
        for x in jax.tree_util.tree_leaves(args)
        if getattr(x, "sharding", None) is not None
        for d in x.sharding.device_set
    }
    return sorted(found, key=lambda d: d.id) if found else [jax.devices()[0]]


def _load(path: Path, devices: list):
    from jax.experimental import serialize_executable

    try:
        _prepare_lapack()
        _pickle_equinox_missing()
        with open(path, "rb") as f:
            entry = pickle.load(f)
        exe = serialize_executable.deserialize_and_load(
            entry["serialized"],
            entry["in_tree"],
            entry["out_tree"],
            backend=devices[0].client,
            execution_devices=devices,
        )
        os.utime(path)  # recently used: pruned last
        return exe
    except Exception:  # noqa: BLE001  (corrupt, truncated or foreign: compile again)
        path.unlink(missing_ok=True)
        return None


def _store(path: Path, exe) -> None:
    from jax.experimental import serialize_executable

    from .files import write_atomic

    try:
        serialized, in_tree, out_tree = serialize_executable.serialize(exe)
        _pickle_equinox_missing()
        blob = pickle.dumps({"serialized": serialized, "in_tree": in_tree, "out_tree": out_tree})
    except Exception:  # noqa: BLE001  (host callbacks: this program stays in memory only)
        return
    try:
        write_atomic(path, blob)
        _prune(path.parent)
    except OSError:  # a read-only or full cache directory only costs the next run time
        pass


def _prune(directory: Path) -> None:
    entries = sorted(directory.glob("*.jaxexe"), key=lambda p: p.stat().st_mtime, reverse=True)
    total = 0
    for entry in entries:
        total += entry.stat().st_size
        if total > _MAX_BYTES:
            entry.unlink(missing_ok=True)


def clear() -> int:
    """Delete every entry of the disk cache (and this process's); returns the count."""
    _MEMORY.clear()
    directory = cache_dir()
    if directory is None or not directory.exists():
        return 0
    entries = list(directory.glob("*.jaxexe"))
    for entry in entries:
        entry.unlink(missing_ok=True)
    return len(entries)
