"""Output files: atomic (nothing half-written is ever left under its final name), a
rerun replaces an earlier run's files (no stale ones), CSV and JSON, and the versions
that produced them."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_atomic(path: str | os.PathLike, data: str | bytes) -> None:
    """Write `data` to a temporary file beside `path`, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; use the usual mode
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def csv_text(header, rows) -> str:
    """CSV text: fields holding commas quoted (e.g. the column `command.offsets[0,1]`),
    integers and strings as they are, other numbers as `repr(float(x))` (round-trips)."""
    cell = lambda x: x if isinstance(x, (int, str, np.integer)) else repr(float(x))
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([cell(x) for x in row] for row in rows)
    return buf.getvalue()


def write_json(path: str | os.PathLike, obj) -> None:
    write_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def clear_outputs(out: str | os.PathLike, names) -> None:
    """Remove the files (and folders) `names` that an earlier run wrote into `out`, so a
    rerun that writes fewer of them (e.g. without a figure) leaves none stale. Only the
    names a command owns are touched; anything else in `out` stays."""
    out = Path(out)
    for name in names:
        path = out / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)


@contextlib.contextmanager
def staged_dir(out: str | os.PathLike, owned=()):
    """Yield a temporary directory beside `out`; on success move its files into `out`.

    Each file lands with an atomic rename, so a run that fails part-way leaves `out`
    as it was; then the files under `owned` (names of files and folders a command
    writes) that this run did not write are removed.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp"))
    try:
        yield tmp
        written = {src.relative_to(tmp) for src in tmp.rglob("*") if src.is_file()}
        for rel in sorted(written):
            dst = out / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(tmp / rel, dst)
        for name in owned:  # what an earlier run wrote and this one did not
            path = out / name
            if path.is_dir():
                for file in path.rglob("*"):
                    if file.is_file() and file.relative_to(out) not in written:
                        file.unlink()
            elif Path(name) not in written:
                path.unlink(missing_ok=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def versions() -> dict[str, str]:
    """Python and package versions, for the provenance of output files."""
    import sys
    from importlib import metadata

    out = {"python": sys.version.split()[0]}
    for pkg in ("jaxphal", "jax", "jaxlib", "diffrax", "equinox", "optax", "numpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out
