"""TOML configs: schema, validation, overrides, and conversion to `Config`.

Every error is a `ConfigError` whose message names the key (or file) and the problem
in one line, e.g. ``controller.kp: must be >= 0, got -1.0``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
import re
import tomllib
from collections.abc import Iterable, Mapping
from importlib import resources
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._params import MTU, Command, Config, Controller, Drive, Joint, Options, Params, Path, Phalange
from ._paths import JOINT_KINDS, KINDS, TIP_KINDS, offset_shape


class ConfigError(ValueError):
    """A config file, key or value that cannot be used; the message is one line."""


@dataclasses.dataclass(frozen=True)
class Spec:
    # "float" | "vec3" | "points" | "int" | "bool" | "choice", and for chains:
    # "floats" (a number, or one per segment or, with per = "MTU", per MTU), "vec3s"
    # ([x, y, z], or one per segment), "ints", "strings", "paths" (per MTU, a list of
    # [x, y, z]), "int_paths" (per MTU, a list of ints), "knots" (per knot, [x, y, z] or
    # one [x, y, z] per segment)
    kind: str
    unit: str
    doc: str
    check: str = ""  # "" | ">0" | ">=0"
    choices: tuple = ()
    default: Any = None  # None: required
    limit: float | None = None  # |value| <= limit (an upper bound where check is ">0")
    limit_text: str = ""  # how messages name the limit, e.g. "pi/2"
    empty: bool = False  # a required list that may be empty (no MTUs)
    per: str = "segment"  # what a "floats" list has one value per: "segment" | "MTU"


_RR = ("flexion", "adduction")  # rest-to-rest tip kinds
_MAX_RTOL, _MAX_ATOL, _MAX_STEPS = 1e-2, 1e-3, 1_000_000
# Saved output: a `Trajectory` holds 195 float64 per saved sample with the energy ledger
# (157 without; measured with `jax.tree_util.tree_leaves`): ~200 as a round figure.
_SAMPLE_BYTES = 200 * 8
_MAX_SAVE_BYTES = 2 * 2**30
SCHEMA: dict[str, dict[str, Spec]] = {
    "phalange": {
        "length": Spec("floats", "m", "length l", ">0"),
        "radius": Spec("floats", "m", "radius r", ">0"),
        "mass": Spec("floats", "kg", "mass m", ">0"),
        "parent": Spec(
            "ints", "", "parent of each segment (-1: the ground), default a chain", default=()
        ),
        "names": Spec("strings", "", "segment names", default=()),
        "base": Spec(
            "vec3",
            "m",
            "ground anchor of ground-parented segments, inertial frame",
            default=(0.0, 0.0, 0.0),
        ),
    },
    "joint": {
        "kt": Spec("vec3s", "N/m", "translational stiffness K_t, inertial x y z", ">=0"),
        "rt": Spec("vec3s", "N s/m", "translational damping R_t, inertial x y z", ">=0"),
        "kr": Spec("vec3s", "N m/rad", "rotational stiffness K_r, body x y z", ">=0"),
        "rr": Spec("vec3s", "N m s/rad", "rotational damping R_r, body x y z", ">=0"),
    },
    "drive": {
        "kd": Spec("float", "N/m", "tip drive stiffness K_d", ">0", choices=TIP_KINDS),
        "rd": Spec("float", "N s/m", "tip drive damping R_d", ">=0", choices=TIP_KINDS),
        "kr": Spec(
            "vec3s",
            "N m/rad",
            "joint drive stiffness K_dr, body x y z",
            ">0",
            choices=JOINT_KINDS,
        ),
        "rr": Spec(
            "vec3s",
            "N m s/rad",
            "joint drive damping R_dr, body x y z",
            ">=0",
            choices=JOINT_KINDS,
        ),
    },
    "controller": {
        "kp": Spec("floats", "N/m", "MTC proportional gain K_P (or one per MTU)", ">=0", per="MTU"),
        "rd": Spec("floats", "N s/m", "MTC derivative gain R_D (or one per MTU)", ">=0", per="MTU"),
        # > 0: F_PT normalises `slack_penalty` (NaN at 0).
        "pretension": Spec("float", "N", "pre-tension F_PT", ">0"),
    },
    "mtu": {
        "kse": Spec("float", "N/m", "series-elastic stiffness K_SE", ">0"),
        "rde": Spec("float", "N s/m", "damping element R_DE", ">0"),
        "pe_a": Spec("float", "N", "PE force scale a in a (exp(b q_PE / L0) - 1)", ">0"),
        "pe_b": Spec("float", "-", "PE exponent b", ">0"),
        "rest_length": Spec("float", "m", "muscle rest length L0", ">0"),
        "free_mass": Spec("float", "kg", "free-end point mass delta m", ">0"),
        "insertions": Spec(
            "points", "m", "insertions P_i, body coordinates of insertion_segment", empty=True
        ),
        "origins": Spec(
            "points", "m", "origins H_i, body coordinates of origin_segment", empty=True
        ),
        "origin_segment": Spec(
            "ints", "", "segment of each origin (-1: the ground, inertial frame)", default=()
        ),
        "insertion_segment": Spec(
            "ints", "", "segment of each insertion (default: the last)", default=()
        ),
        "via": Spec(
            "paths",
            "m",
            "per MTU, via points from origin to insertion, body coordinates",
            default=(),
        ),
        "via_segment": Spec("int_paths", "", "per MTU, the segment of each via point", default=()),
        "names": Spec("strings", "", "MTU names", default=()),
    },
    "trajectory": {
        "kind": Spec("choice", "", "desired motion", choices=KINDS),
        "t_start": Spec("float", "s", "start of the motion", ">=0"),
        "amplitude": Spec(
            "float",
            "rad",
            "rest-to-rest angle theta_f",
            choices=_RR,
            limit=math.pi / 2,  # the joint's range
            limit_text="pi/2 rad (the joint's range)",
        ),
        "rise": Spec(
            "float", "s", "duration of the outward motion", ">0", choices=(*_RR, "joints")
        ),
        "dwell": Spec("float", "s", "hold at the amplitude", ">=0", choices=(*_RR, "joints")),
        "fall": Spec("float", "s", "duration of the return", ">0", choices=(*_RR, "joints")),
        "angles": Spec(
            "vec3s",
            "rad",
            "joint angle amplitudes A_k, body x y z per joint",
            choices=JOINT_KINDS,
            limit=math.pi / 2,
            limit_text="pi/2 rad (the joint's range)",
        ),
        "phase": Spec("vec3s", "rad", "phases per joint, body x y z", choices=("periodic",)),
        "frequency": Spec("float", "Hz", "frequency f", ">0", choices=("periodic",)),
        "radius": Spec("float", "m", "circle radius r_c", ">0", choices=("circumduction",)),
        "rpm": Spec("float", "rev/min", "circling speed N", ">0", choices=("circumduction",)),
    },
    "sim": {
        "t_end": Spec("float", "s", "simulated time", ">0"),
        "save_dt": Spec("float", "s", "output sampling interval", ">0"),
        "gravity": Spec("vec3", "m/s^2", "gravity vector", default=(0.0, 0.0, 0.0)),
        "energy": Spec(
            "bool", "", "integrate the energy ledger (work, heat) with the state", default=True
        ),
    },
    "command": {
        "offsets": Spec(
            "knots",
            "",  # m on tip paths, rad on joint paths (the doc says)
            "offsets of the commanded path at uniform knots from trajectory.t_start to "
            "sim.t_end (trajectory optimisation): per knot, the tip's [x, y, z] (tip "
            "paths, m) or one [x, y, z] per joint, body axes (joint paths, rad)",
            default=(),
        ),
    },
    "solver": {
        "name": Spec(
            "choice",
            "",
            "solver: auto (rodas4 for forward solves and sweeps, "
            "kvaerno5 for gradients), rodas4 (Rosenbrock) or one of diffrax's",
            default="auto",
            choices=(
                "auto",
                "kvaerno3",
                "kvaerno4",
                "kvaerno5",
                "rodas4",
                "tsit5",
                "dopri5",
                "dopri8",
            ),
        ),
        "root_finder": Spec(
            "choice",
            "",
            "stage solves of implicit solvers: newton = "
            "Jacobian every iteration (robust), chord = once per stage (cheaper), "
            "chord-step = once per step (cheapest in vmapped sweeps)",
            default="newton",
            choices=("newton", "chord", "chord-step"),
        ),
        # Tolerances are capped: looser ones give `ok` results that are silently wrong
        # (rtol = 10, atol = 1 was reported `ok` with twice the tip error).
        "rtol": Spec(
            "float",
            "-",
            "relative tolerance (<= 1e-2: looser gives wrong results reported ok)",
            ">0",
            limit=_MAX_RTOL,
            limit_text="0.01 (looser gives wrong results reported ok)",
        ),
        "atol": Spec(
            "float",
            "SI",
            "absolute tolerance (<= 1e-3: looser gives wrong results reported ok)",
            ">0",
            limit=_MAX_ATOL,
            limit_text="0.001 (looser gives wrong results reported ok)",
        ),
        # A ceiling, so that a stuck solve stops.
        "max_steps": Spec(
            "int",
            "-",
            "maximum number of solver steps (<= 1000000)",
            ">0",
            limit=_MAX_STEPS,
            limit_text="1000000 (a ceiling, so that a stuck solve stops)",
        ),
        "pcoeff": Spec("float", "-", "PID controller proportional coefficient", ">=0", default=0.3),
        "icoeff": Spec("float", "-", "PID controller integral coefficient", ">0", default=0.3),
    },
}
# Values kept unused by the other trajectory kinds (they still live in `Path`).
_PATH_FILLER = {
    "amplitude": 0.0,
    "rise": 1.0,
    "dwell": 0.0,
    "fall": 1.0,
    "radius": 1.0,
    "rpm": 1.0,
    "angles": (0.0, 0.0, 0.0),
    "phase": (0.0, 0.0, 0.0),
    "frequency": 1.0,
}
_DRIVE_FILLER = {"kd": 1.0, "rd": 0.0, "kr": (0.0, 0.0, 0.0), "rr": (0.0, 0.0, 0.0)}
_MIN_TENDON = 1e-9  # [m] an origin closer than this to its insertion is degenerate
_ON_BONE = 1e-9  # [m] how far outside the phalange's cylinder an insertion may round


def _bounds(key: str, v: float | int, spec: Spec) -> None:
    if spec.check == ">0" and not v > 0:
        raise ConfigError(f"{key}: must be > 0, got {v}")
    if spec.check == ">=0" and not v >= 0:
        raise ConfigError(f"{key}: must be >= 0, got {v}")
    if spec.limit is not None and not abs(v) <= spec.limit:
        limit = spec.limit_text or f"{spec.limit:g}"
        bound = f"<= {limit}" if spec.check else f"within +-{limit}"
        raise ConfigError(f"{key}: must be {bound}, got {v}")


def _number(key: str, v: Any, spec: Spec) -> float:
    """The per-value check of a number against its `Spec` (every path: TOML, --set,
    --grid, `sweep`, `set_param`); one-line message naming the key, value and range."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ConfigError(f"{key}: expected a number, got {type(v).__name__} {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ConfigError(f"{key}: must be finite, got {v}")
    _bounds(key, v, spec)
    return v


def _vector(key: str, v: Any, spec: Spec) -> list[float]:
    if not isinstance(v, list | tuple) or len(v) != 3:
        raise ConfigError(f"{key}: expected 3 numbers [x, y, z], got {v!r}")
    return [_number(f"{key}[{i}]", x, spec) for i, x in enumerate(v)]


def _list(key: str, v: Any, what: str) -> list:
    if not isinstance(v, list | tuple):
        raise ConfigError(f"{key}: expected a list of {what}, got {v!r}")
    return list(v)


def _int(key: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{key}: expected an integer, got {type(v).__name__} {v!r}")
    return v


def _value(key: str, v: Any, spec: Spec) -> Any:
    if spec.kind == "float":
        return _number(key, v, spec)
    if spec.kind == "floats":  # one number, or one per segment (or MTU)
        if isinstance(v, list | tuple):
            if not v:
                raise ConfigError(f"{key}: expected a number or one number per {spec.per}, got []")
            return [_number(f"{key}[{i}]", x, spec) for i, x in enumerate(v)]
        return _number(key, v, spec)
    if spec.kind == "vec3":
        return _vector(key, v, spec)
    if spec.kind == "vec3s":  # [x, y, z], or one per segment
        if isinstance(v, list | tuple) and v and all(isinstance(x, list | tuple) for x in v):
            return [_vector(f"{key}[{i}]", x, spec) for i, x in enumerate(v)]
        return _vector(key, v, spec)
    if spec.kind == "knots":  # per knot, as "vec3s"; `_command` checks the shape
        row = dataclasses.replace(spec, kind="vec3s")
        return [_value(f"{key}[{i}]", k, row) for i, k in enumerate(_list(key, v, "knots"))]
    if spec.kind == "points":
        if not isinstance(v, list | tuple) or (not v and spec.default is None and not spec.empty):
            raise ConfigError(f"{key}: expected a non-empty list of [x, y, z] points, got {v!r}")
        return [_vector(f"{key}[{i}]", p, spec) for i, p in enumerate(v)]
    if spec.kind == "paths":
        return [
            [
                _vector(f"{key}[{i}][{j}]", p, spec)
                for j, p in enumerate(_list(f"{key}[{i}]", q, "points"))
            ]
            for i, q in enumerate(_list(key, v, "lists of [x, y, z] points, one per MTU"))
        ]
    if spec.kind == "ints":
        return [_int(f"{key}[{i}]", x) for i, x in enumerate(_list(key, v, "integers"))]
    if spec.kind == "int_paths":
        return [
            [_int(f"{key}[{i}][{j}]", x) for j, x in enumerate(_list(f"{key}[{i}]", q, "integers"))]
            for i, q in enumerate(_list(key, v, "lists of integers, one per MTU"))
        ]
    if spec.kind == "strings":
        out = _list(key, v, "strings")
        for i, x in enumerate(out):
            if not isinstance(x, str):
                raise ConfigError(f"{key}[{i}]: expected a string, got {x!r}")
        return out
    if spec.kind == "int":
        _int(key, v)
        _bounds(key, v, spec)
        return v
    if spec.kind == "bool":
        if not isinstance(v, bool):
            raise ConfigError(f"{key}: expected true or false, got {v!r}")
        return v
    if spec.kind == "choice":
        if not isinstance(v, str) or v not in spec.choices:
            raise ConfigError(f"{key}: expected one of {', '.join(spec.choices)}; got {v!r}")
        return v
    raise AssertionError(spec.kind)


def validate(raw: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Check a nested dict against `SCHEMA`; return it with defaults filled in."""
    for section in raw:
        if section not in SCHEMA:
            raise ConfigError(f"{section}: unknown section; expected one of {', '.join(SCHEMA)}")
    kind = (
        raw.get("trajectory", {}).get("kind") if isinstance(raw.get("trajectory"), dict) else None
    )
    if kind is not None:  # first: which keys are used depends on it
        _value("trajectory.kind", kind, SCHEMA["trajectory"]["kind"])
    out: dict[str, dict[str, Any]] = {}
    for section, specs in SCHEMA.items():
        given = raw.get(section, {})
        if not isinstance(given, Mapping):
            raise ConfigError(f"{section}: expected a table [{section}], got {given!r}")
        for key in given:
            if key not in specs:
                raise ConfigError(
                    f"{section}.{key}: unknown key; expected one of {', '.join(specs)}"
                )
        vals = {}
        for key, spec in specs.items():
            name = f"{section}.{key}"
            only_for = spec.choices if spec.kind != "choice" else ()
            if only_for and kind in KINDS and kind not in only_for:
                if key in given:
                    raise ConfigError(f"{name}: not used by trajectory.kind = {kind!r}")
                continue
            if key in given:
                vals[key] = _value(name, given[key], spec)
            elif spec.default is not None:
                vals[key] = spec.default
            else:
                raise ConfigError(f"{name}: missing (required)")
        out[section] = vals
    _cross_checks(out)
    return out


# Solvers without implicit stages (Rosenbrock, explicit): solver.root_finder does nothing.
_NO_STAGE_SOLVES = ("rodas4", "tsit5", "dopri5", "dopri8")


def _per_segment(c: dict) -> int:
    """Check every per-segment value against the number of segments N; return N."""
    ph = c["phalange"]
    n = len(ph["length"]) if isinstance(ph["length"], list) else 1
    for key in ("radius", "mass"):
        v = ph[key]
        if isinstance(v, list) and len(v) != n:
            raise ConfigError(
                f"phalange.{key}: {len(v)} values for {n} segments (phalange.length); give "
                "one per segment or a single value"
            )
    for section, key in (
        ("joint", "kt"),
        ("joint", "rt"),
        ("joint", "kr"),
        ("joint", "rr"),
        ("drive", "kr"),
        ("drive", "rr"),
        ("trajectory", "angles"),
        ("trajectory", "phase"),
    ):
        v = c[section].get(key)
        if isinstance(v, list) and v and isinstance(v[0], list) and len(v) != n:
            raise ConfigError(
                f"{section}.{key}: {len(v)} rows for {n} segments (phalange.length); give "
                "one [x, y, z] per segment or a single one"
            )
    if ph["names"] and len(ph["names"]) != n:
        raise ConfigError(f"phalange.names: {len(ph['names'])} names for {n} segments")
    if not ph["parent"]:
        ph["parent"] = list(range(-1, n - 1))
    if len(ph["parent"]) != n:
        raise ConfigError(f"phalange.parent: {len(ph['parent'])} parents for {n} segments")
    for k, p in enumerate(ph["parent"]):
        if not -1 <= p < k:
            raise ConfigError(
                f"phalange.parent[{k}]: must be -1 (the ground) or an earlier segment "
                f"(0..{k - 1}; a later one or itself would make a cycle), got {p}"
            )
    return n


def _ancestors(parent, s: int) -> list[int]:
    """s, its parent, ..., the ground (-1)."""
    out = [s]
    while s >= 0:
        s = parent[s]
        out.append(s)
    return out


def _mtu_paths(c: dict, n_seg: int) -> None:
    """MTU counts, segments and path geometry (docs/model.md Sec. 11); fills defaults."""
    mu, ph = c["mtu"], c["phalange"]
    ins, org = mu["insertions"], mu["origins"]
    n = len(ins)
    if len(org) != n:
        raise ConfigError(
            f"mtu.insertions, mtu.origins: {n} insertions for {len(org)} origins; need one "
            "of each per MTU"
        )
    defaults = {
        "origin_segment": [-1] * n,
        "insertion_segment": [n_seg - 1] * n,
        "via": [[] for _ in range(n)],
    }
    for key, value in defaults.items():
        if not mu[key]:
            mu[key] = value
    if not mu["via_segment"] and not any(mu["via"]):
        mu["via_segment"] = [[] for _ in range(n)]
    for key in ("origin_segment", "insertion_segment", "via", "via_segment", "names"):
        if mu[key] and len(mu[key]) != n:
            raise ConfigError(f"mtu.{key}: {len(mu[key])} entries for {n} MTUs (mtu.insertions)")
    for i in range(n):
        if len(mu["via_segment"][i]) != len(mu["via"][i]):
            raise ConfigError(
                f"mtu.via_segment[{i}]: {len(mu['via_segment'][i])} segments for "
                f"{len(mu['via'][i])} via points (mtu.via[{i}])"
            )
    parent = ph["parent"]
    for key, low in (("origin_segment", -1), ("insertion_segment", 0)):
        for i, s in enumerate(mu[key]):
            if not low <= s < n_seg:
                raise ConfigError(
                    f"mtu.{key}[{i}]: must be {low}..{n_seg - 1}"
                    f"{' (-1: the ground)' if low < 0 else ''}, got {s}"
                )
    lengths = np.broadcast_to(np.asarray(ph["length"], float), (n_seg,))
    radii = np.broadcast_to(np.asarray(ph["radius"], float), (n_seg,))
    bases = []
    for p in parent:
        bases.append(np.asarray(ph["base"], float) if p < 0 else bases[p] + [0, lengths[p], 0])
    for i in range(n):
        a, b = (
            _ancestors(parent, mu["origin_segment"][i]),
            _ancestors(parent, mu["insertion_segment"][i]),
        )
        common = next(x for x in a if x in b)
        reach = set(a[: a.index(common) + 1] + b[: b.index(common) + 1])
        for j, s in enumerate(mu["via_segment"][i]):
            if not -1 <= s < n_seg or s not in reach:
                raise ConfigError(
                    f"mtu.via_segment[{i}][{j}]: segment {s} is not on MTU {i}'s path "
                    f"(segments {sorted(reach)} from its origin to its insertion, -1: the ground)"
                )
        p = ins[i]
        k = mu["insertion_segment"][i]
        radial = math.hypot(p[0], p[2])  # on or in the bone: 0 <= y <= l, |(x, z)| <= r
        if not (-_ON_BONE <= p[1] <= lengths[k] + _ON_BONE and radial <= radii[k] + _ON_BONE):
            raise ConfigError(
                f"mtu.insertions[{i}]: {list(map(float, p))} is off "
                f"{'the phalange' if n_seg == 1 else f'segment {k}'} (need "
                f"0 <= y <= length = {lengths[k]} and sqrt(x^2 + z^2) <= radius = "
                f"{radii[k]} m, body coordinates)"
            )
        segs = [mu["origin_segment"][i], *mu["via_segment"][i], k]
        pts = [org[i], *mu["via"][i], p]
        at_rest = [np.asarray(q, float) + (bases[s] if s >= 0 else 0.0) for q, s in zip(pts, segs)]
        names = [
            f"mtu.origins[{i}]",
            *(f"mtu.via[{i}][{j}]" for j in range(len(segs) - 2)),
            f"mtu.insertions[{i}]",
        ]
        for j in range(len(pts) - 1):
            if np.linalg.norm(at_rest[j + 1] - at_rest[j]) < _MIN_TENDON:
                raise ConfigError(
                    f"{names[j + 1]}: coincides with {names[j]} at rest (a zero-length tendon leg)"
                )


def _per_mtu(c: dict) -> None:
    """Check every per-MTU list (`Spec.per`) against the number of MTUs."""
    n = len(c["mtu"]["insertions"])
    for section, specs in SCHEMA.items():
        for key, spec in specs.items():
            v = c[section].get(key)
            if spec.per == "MTU" and isinstance(v, list) and len(v) != n:
                raise ConfigError(
                    f"{section}.{key}: {len(v)} values for {n} MTUs (mtu.insertions); give "
                    "one per MTU or a single value"
                )


def _command(c: dict, n_seg: int) -> None:
    """Each knot of command.offsets has the shape of the path it offsets."""
    kind = c["trajectory"]["kind"]
    shape = offset_shape(kind, n_seg)
    for i, knot in enumerate(c["command"]["offsets"]):
        if np.shape(knot) != shape:
            want = (
                "the tip's [x, y, z]"
                if kind in TIP_KINDS
                else f"{n_seg} rows [x, y, z], one per joint,"
            )
            raise ConfigError(
                f"command.offsets[{i}]: expected {want} for trajectory.kind = {kind!r}, "
                f"got {knot!r}"
            )


def _cross_checks(c: dict) -> None:
    n_seg = _per_segment(c)
    _mtu_paths(c, n_seg)
    _per_mtu(c)
    _command(c, n_seg)
    sim = c["sim"]
    if sim["save_dt"] > sim["t_end"]:
        raise ConfigError(
            f"sim.save_dt: must be <= sim.t_end = {sim['t_end']}, got {sim['save_dt']}"
        )
    n_save = sim["t_end"] / sim["save_dt"] + 1
    if n_save * _SAMPLE_BYTES > _MAX_SAVE_BYTES:
        raise ConfigError(
            f"sim.save_dt: {n_save:.1e} saved samples would take "
            f"~{n_save * _SAMPLE_BYTES / 1e9:.3g} GB (limit 2 GiB); raise save_dt or lower t_end"
        )
    ratio = sim["t_end"] / sim["save_dt"]
    if abs(ratio - round(ratio)) > 1e-9 * ratio:
        raise ConfigError(
            f"sim.save_dt: must divide sim.t_end = {sim['t_end']} evenly, got {sim['save_dt']}"
        )
    so = c["solver"]
    if (
        so["name"] in _NO_STAGE_SOLVES
        and so["root_finder"] != SCHEMA["solver"]["root_finder"].default
    ):
        raise ConfigError(
            f"solver.root_finder: {so['root_finder']!r} does nothing with solver.name = "
            f'{so["name"]!r} (no stage solves); set solver.root_finder = "newton" (the '
            "default) or an implicit solver"
        )
    t_start = c["trajectory"]["t_start"]
    if c["command"]["offsets"] and not t_start < sim["t_end"]:
        raise ConfigError(
            f"trajectory.t_start: must be < sim.t_end = {sim['t_end']} when command.offsets "
            f"has knots (they span t_start to t_end), got {t_start}"
        )


def parse_override(text: str) -> tuple[str, Any]:
    """'section.key=value' with a TOML value (bare words are strings)."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or key.count(".") != 1:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    try:
        return key, tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return key, value.strip()


def apply_overrides(raw: dict, overrides: Mapping[str, Any] | Iterable[str] | None) -> dict:
    """Copy of `raw` with 'section.key' -> value overrides applied (not yet validated)."""
    raw = {k: dict(v) if isinstance(v, Mapping) else v for k, v in raw.items()}
    if overrides is None:
        return raw
    items = overrides.items() if isinstance(overrides, Mapping) else map(parse_override, overrides)
    for key, value in items:
        section, _, name = key.partition(".")
        if section not in SCHEMA:
            raise ConfigError(
                f"{key}: unknown section {section!r}; expected one of {', '.join(SCHEMA)}"
            )
        if name not in SCHEMA[section]:
            raise ConfigError(f"{key}: unknown key; expected one of {', '.join(SCHEMA[section])}")
        raw.setdefault(section, {})[name] = value
    return raw


def case_names() -> list[str]:
    """Names of the shipped cases (package data `jaxphal/configs/*.toml`)."""
    return sorted(
        p.name[:-5]
        for p in resources.files("jaxphal.configs").iterdir()
        if p.name.endswith(".toml")
    )


def case_path(case: str | os.PathLike) -> pathlib.Path:
    """The TOML file of `case`: a path to a file, or the name of a shipped case
    (`case_names()`), e.g. "flexion". A path that exists wins over a case name."""
    path = pathlib.Path(case)
    if path.exists() or path.suffix == ".toml" or len(path.parts) > 1:
        return path
    if str(case) in case_names():
        return pathlib.Path(str(resources.files("jaxphal.configs") / f"{case}.toml"))
    raise ConfigError(f"{case}: no such config file or case; cases: {', '.join(case_names())}")


def read_toml(path: str | os.PathLike, _seen: tuple = ()) -> dict:
    """The TOML file of `path` (see `case_path`) as a dict. A top-level
    `extends = "other"` (a shipped case's name, or a file relative to this one) takes
    every value of that config and replaces those this file gives, key by key; a
    `[trajectory]` given replaces the other's whole (a motion is one unit)."""
    path = case_path(path)
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a config file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}") from None
    base = raw.pop("extends", None)
    if base is None:
        return raw
    if not isinstance(base, str):
        raise ConfigError(f"{path}: extends: expected a case name or file, got {base!r}")
    local = path.parent / base
    target = local if local.suffix == ".toml" and local.exists() else base
    key = str(case_path(target).resolve())
    if key in _seen or key == str(path.resolve()):
        raise ConfigError(f"{path}: extends: {base!r} extends this file again (a cycle)")
    merged = read_toml(target, (*_seen, str(path.resolve())))
    for section, values in raw.items():
        if (
            section != "trajectory"
            and isinstance(values, dict)
            and isinstance(merged.get(section), dict)
        ):
            merged[section] = {**merged[section], **values}
        else:
            merged[section] = values
    return merged


def from_dict(raw: Mapping[str, Any]) -> Config:
    """Validated nested dict -> `Config` (float64 leaves, static options)."""
    c = validate(raw)
    f = lambda x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
    ph, jt, dr, ct, mu, tr, sim, cmd, so = (c[s] for s in SCHEMA)
    path = {**_PATH_FILLER, **tr}
    drive = {**_DRIVE_FILLER, **dr}
    n_via = max(map(len, mu["via"]), default=0)
    via = np.zeros((len(mu["via"]), n_via, 3))
    for i, points in enumerate(mu["via"]):
        if points:
            via[i, : len(points)] = points
    params = Params(
        phalange=Phalange(
            f(ph["length"]),
            f(ph["radius"]),
            f(ph["mass"]),
            f(ph["base"]),
            parent=tuple(ph["parent"]),
            names=tuple(ph["names"]),
        ),
        joint=Joint(f(jt["kt"]), f(jt["rt"]), f(jt["kr"]), f(jt["rr"])),
        drive=Drive(*(f(drive[k]) for k in ("kd", "rd", "kr", "rr"))),
        controller=Controller(f(ct["kp"]), f(ct["rd"]), f(ct["pretension"])),
        mtu=MTU(
            *(f(mu[k]) for k in ("kse", "rde", "pe_a", "pe_b", "rest_length", "free_mass")),
            insertions=f(mu["insertions"]).reshape(-1, 3),
            origins=f(mu["origins"]).reshape(-1, 3),
            via=f(via),
            origin_segment=tuple(mu["origin_segment"]),
            insertion_segment=tuple(mu["insertion_segment"]),
            via_segment=tuple(map(tuple, mu["via_segment"])),
            names=tuple(mu["names"]),
        ),
        path=Path(
            kind=path["kind"],
            **{k: f(path[k]) for k in _PATH_FILLER if k != "kind"},
            t_start=f(path["t_start"]),
        ),
        gravity=f(sim["gravity"]),
        command=Command(
            f(cmd["offsets"]).reshape(-1, *offset_shape(path["kind"], len(ph["parent"]))),
            f(sim["t_end"]),
        ),
    )
    options = Options(
        t_end=sim["t_end"],
        save_dt=sim["save_dt"],
        solver=so["name"],
        root_finder=so["root_finder"],
        rtol=so["rtol"],
        atol=so["atol"],
        max_steps=so["max_steps"],
        pcoeff=so["pcoeff"],
        icoeff=so["icoeff"],
        energy=sim["energy"],
    )
    return Config(params, options)


def load_config(
    path: str | os.PathLike, overrides: Mapping[str, Any] | Iterable[str] | None = None
) -> Config:
    """Read a TOML config (a file or a shipped case's name, see `case_path`), apply
    'section.key' overrides, validate, build a `Config`.

    >>> cfg = load_config("flexion", {"controller.kp": 1e4})
    """
    return from_dict(apply_overrides(read_toml(path), overrides))


def to_dict(config: Config) -> dict[str, dict[str, Any]]:
    """`Config` -> nested dict in the TOML layout (inverse of `from_dict`)."""
    p, o = config.params, config.options
    py = lambda x: np.asarray(x).tolist()  # noqa: E731
    kind = p.path.kind
    traj = {"kind": kind, "t_start": py(p.path.t_start)}
    for key, spec in SCHEMA["trajectory"].items():
        if spec.kind != "choice" and key != "t_start" and kind in spec.choices:
            traj[key] = py(getattr(p.path, key))
    ph, mu = p.phalange, p.mtu
    phalange = {k: py(getattr(ph, k)) for k in ("length", "radius", "mass")}
    if ph.n > 1 or ph.parent != (-1,):
        phalange["parent"] = list(ph.parent)
    if ph.names:
        phalange["names"] = list(ph.names)
    if np.any(np.asarray(ph.base) != 0):
        phalange["base"] = py(ph.base)
    mtu = {k: py(getattr(mu, k)) for k in SCHEMA["mtu"] if k not in _MTU_STRUCTURE}
    if any(s != -1 for s in mu.origin_segment):
        mtu["origin_segment"] = list(mu.origin_segment)
    if any(s != ph.n - 1 for s in mu.insertion_segment):
        mtu["insertion_segment"] = list(mu.insertion_segment)
    if any(mu.via_count):
        via = np.asarray(mu.via)
        mtu["via"] = [via[i, :c].tolist() for i, c in enumerate(mu.via_count)]
        mtu["via_segment"] = [list(v) for v in mu.via_segment]
    if mu.names:
        mtu["names"] = list(mu.names)
    drive = {
        k: py(getattr(p.drive, k)) for k, spec in SCHEMA["drive"].items() if kind in spec.choices
    }
    return {
        "phalange": phalange,
        "joint": {k: py(getattr(p.joint, k)) for k in SCHEMA["joint"]},
        "drive": drive,
        "controller": {k: py(getattr(p.controller, k)) for k in SCHEMA["controller"]},
        "mtu": mtu,
        "trajectory": traj,
        "sim": {
            "t_end": o.t_end,
            "save_dt": o.save_dt,
            "gravity": py(p.gravity),
            "energy": o.energy,
        },
        "command": {"offsets": py(p.command.offsets)},
        "solver": {
            "name": o.solver,
            "root_finder": o.root_finder,
            "rtol": o.rtol,
            "atol": o.atol,
            "max_steps": o.max_steps,
            "pcoeff": o.pcoeff,
            "icoeff": o.icoeff,
        },
    }


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(type(v))


def dumps(config: Config, header: str = "") -> str:
    """A complete, commented TOML text for `config` (loads back to the same values)."""
    lines = [f"# {line}" for line in header.splitlines()]
    for section, values in to_dict(config).items():
        lines += ["", f"[{section}]"]
        for key, value in values.items():
            spec = SCHEMA[section][key]
            unit = f" [{spec.unit}]" if spec.unit else ""
            if spec.kind in ("points", "knots") and value:  # one point (knot) per line
                item = "knot" if spec.kind == "knots" else "MTU"
                lines.append(f"{key} = [  # {spec.doc}{unit}")
                lines += [f"    {_toml_value(v)},  # {item} {i + 1}" for i, v in enumerate(value)]
                lines.append("]")
            else:
                lines.append(f"{key} = {_toml_value(value)}  # {spec.doc}{unit}")
    return "\n".join(lines).lstrip("\n") + "\n"


_MTU_STRUCTURE = ("origin_segment", "insertion_segment", "via", "via_segment", "names")


# ------------------------------------------------------------------ parameter paths
_SECTION_FIELD = {"trajectory": "path"}
TRACED = tuple(
    f"{s}.{k}"
    for s, specs in SCHEMA.items()
    if s not in ("solver",)
    for k, spec in specs.items()
    if spec.kind in ("float", "floats", "vec3", "vec3s", "points", "paths", "knots")
    and (s, k) not in (("sim", "t_end"), ("sim", "save_dt"))
)


# Parameters that may be one value for every MTU or one per MTU (`per_mtu`).
PER_MTU = tuple(
    f"{s}.{k}" for s, specs in SCHEMA.items() for k, spec in specs.items() if spec.per == "MTU"
)


_INDEXED = re.compile(r"^(?P<path>[a-z_]+\.[a-z_]+)(?:\[(?P<idx>\d+(?:,\d+)*)\])?$")


def _getter(path: str):
    if path not in TRACED:
        raise ConfigError(f"{path}: not a traced parameter; expected one of {', '.join(TRACED)}")
    section, key = path.split(".")
    if (section, key) == ("sim", "gravity"):
        return lambda p: p.gravity
    field = _SECTION_FIELD.get(section, section)
    return lambda p: getattr(getattr(p, field), key)


def _parse(params: Params, name: str):
    """(getter of the whole leaf, index) for 'section.key' or 'section.key[i,...]'."""
    m = _INDEXED.match(name)
    if not m:
        raise ConfigError(f"{name}: expected section.key, section.key[i] or section.key[i,j,...]")
    get = _getter(m["path"])
    spec = _spec(m["path"])
    kind = params.path.kind
    if spec.kind != "choice" and spec.choices and kind not in spec.choices:
        raise ConfigError(f"{name}: not used by trajectory.kind = {kind!r}")
    idx = tuple(int(i) for i in m["idx"].split(",")) if m["idx"] else ()
    if idx:
        shape = get(params).shape
        if not shape and m["path"] in PER_MTU:
            raise ConfigError(
                f"{name}: {m['path']} is one value for every MTU; give one per MTU (a list "
                "in the config, or --per-mtu) to index it"
            )
        if len(idx) != len(shape) or any(i >= n for i, n in zip(idx, shape)):
            raise ConfigError(
                f"{name}: {m['path']} has shape {tuple(shape)}; index it with "
                f"{len(shape)} number(s) below {tuple(shape)}"
                if shape
                else f"{name}: {m['path']} is a scalar; give no index"
            )
    return get, idx


def _spec(name: str) -> Spec:
    """The `Spec` of a traced path; an indexed one ('joint.kr[0]') gets its leaf's."""
    m = _INDEXED.match(name)
    if not m:
        raise ConfigError(f"{name}: expected section.key, section.key[i] or section.key[i,j,...]")
    _getter(m["path"])  # a ConfigError unless it is a traced parameter
    section, key = m["path"].split(".")
    return SCHEMA[section][key]


def check_value(name: str, value) -> None:
    """Raise a `ConfigError` unless every number of `value` is allowed at the traced path
    `name` ('controller.kp', 'joint.kr[0]'): `_number`, the check TOML and --set values
    get, applied to each entry (named 'joint.kr[1]' where `value` is an array). JAX
    tracers (values under jit, grad or vmap) cannot be checked and pass unchecked."""
    spec = _spec(name)
    if isinstance(value, jax.core.Tracer):
        return
    a = np.asarray(value)
    if a.dtype.kind not in "iuf":
        raise ConfigError(f"{name}: expected a number, got {a.dtype} {value!r}")
    a = a.astype(float)
    if a.ndim == 0:
        _number(name, float(a), spec)
        return
    for idx in np.ndindex(a.shape):
        _number(f"{name}[{','.join(map(str, idx))}]", float(a[idx]), spec)


def check_values(config: Config, name: str, values) -> None:
    """`check_value` for each of `values` at `name`, then the cross checks of `validate`
    on `config` with that value in place (e.g. trajectory.t_start < sim.t_end with
    knots): what a sweep runs on every grid value before anything compiles."""
    values = list(dict.fromkeys(np.asarray(values, dtype=float).ravel().tolist()))
    for v in values:
        check_value(name, v)
    m = _INDEXED.match(name)
    section, key = m["path"].split(".")
    raw = to_dict(config)
    if key not in raw[section]:  # a leaf the TOML layout leaves out at its default
        return
    idx = tuple(int(i) for i in m["idx"].split(",")) if m["idx"] else ()
    for v in values:
        leaf = _placed(raw[section][key], idx, float(v))
        validate({**raw, section: {**raw[section], key: leaf}})


def _placed(leaf, idx: tuple, v: float):
    """Copy of the nested list `leaf` with entry `idx` set to `v` (all of it if `idx` is
    empty: a scalar, or every entry of an array broadcast)."""
    if not idx:
        return [_placed(x, (), v) for x in leaf] if isinstance(leaf, list) else v
    out = list(leaf)
    out[idx[0]] = _placed(out[idx[0]], idx[1:], v)
    return out


def get_param(params: Params, path: str):
    """The traced value named by a dotted config path: 'controller.kp', or one entry of
    an array leaf, 'joint.kr[0]', 'mtu.insertions[1,2]'."""
    get, idx = _parse(params, path)
    return get(params)[idx] if idx else get(params)


def per_mtu(config: Config) -> Config:
    """`config` with every `PER_MTU` parameter (controller.kp, controller.rd) given one
    value per MTU, (n_mtu,): a single value repeated, a list kept. The same model; its
    gains can then be tuned, swept and differentiated MTU by MTU."""
    params = config.params
    for path in PER_MTU:
        get = _getter(path)
        params = eqx.tree_at(get, params, jnp.broadcast_to(get(params), (params.n_mtu,)))
    return Config(params, config.options)


def set_param(params: Params, path: str, value) -> Params:
    """`params` with the value at dotted `path` (as for `get_param`) replaced; the leaf
    keeps its dtype and shape. The one way parameters are set (sweeps, tuning, CLI).

    A concrete `value` gets the config's per-value check (`check_value`: a `ConfigError`
    such as ``mtu.kse: must be > 0, got -100000.0``). A JAX tracer (under jit, grad or
    vmap) cannot be checked and is set as given: check values before tracing (`sweep`
    checks its grid first)."""
    get, idx = _parse(params, path)
    check_value(path, value)
    old = get(params)
    value = jnp.asarray(value, dtype=old.dtype)
    new = old.at[idx].set(value) if idx else jnp.broadcast_to(value, old.shape)
    return eqx.tree_at(get, params, new)
