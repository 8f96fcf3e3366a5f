"""Differentiable rollouts: objectives, gradients in forward or reverse mode, tuning.

A set of traced parameters, named by dotted config paths ("controller.kp",
"command.offsets", ...), is mapped to one flat vector `z`. Positive parameters live in
log space, z = log(theta), so gains stay positive under any update; the rest (command
offsets, signed amplitudes) are scaled, z = theta / scale, with scale the largest |theta|
at the start or `ZERO_SCALE` (1 mm for tip offsets, 1 mrad for joint offsets) if they all
start at zero. A parameter's every entry is its own component of z: per-MTU gains
(`jaxphal._config.per_mtu`) are tuned MTU by MTU.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping, Sequence

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _metrics, cache
from ._config import SCHEMA, ConfigError, _spec, get_param, set_param
from ._params import Config, Options, Params
from ._solve import Trajectory, solve

MODES = ("auto", "forward", "reverse")
ZERO_SCALE = 1e-3  # z-units of a linear parameter that starts at 0 (1 mm, 1 mrad of offset)
FORWARD_MAX_PARAMS = 4  # forward mode costs ~1 solve per parameter; reverse ~4 solves


def rollout(params: Params, options: Options, command=None, *, mode: str = "reverse") -> Trajectory:
    """The trajectory as a differentiable function of `params` (and of an optional
    command offset array, shaped as `params.command.offsets`, replacing it).

    `mode` picks the diffrax adjoint: "reverse" (`RecursiveCheckpointAdjoint`, for
    `jax.grad`/`jax.jacrev`) or "forward" (`ForwardMode`, for `jax.jvp`/`jax.jacfwd`).
    Failed solves return non-finite states (and so non-finite losses), never silently.
    """
    if command is not None:
        params = eqx.tree_at(lambda p: p.command.offsets, params, command)
    adjoint = {"reverse": dfx.RecursiveCheckpointAdjoint(), "forward": dfx.ForwardMode()}[mode]
    return solve(params, options, throw=False, adjoint=adjoint)


# ------------------------------------------------------------------ objectives
@dataclasses.dataclass(frozen=True)
class Objective:
    """sum_k weight_k * loss_k(traj) / scale_k, each loss from `_metrics.LOSSES`.

    `scale_k` is the loss at the starting parameters when `normalise` is set, so that
    terms with different units are traded at equal relative change (J = sum of weights
    at the start).
    """

    weights: tuple[tuple[str, float], ...]
    normalise: bool = True

    @classmethod
    def parse(cls, text: str) -> Objective:
        """'default' or 'name[=weight],name[=weight],...' (e.g. 'tip_mse_mm2,effort=0.1')."""
        if text == "default":
            return DEFAULT_OBJECTIVE
        weights = []
        for item in text.split(","):
            name, _, w = item.partition("=")
            name = name.strip()
            if name not in _metrics.LOSSES:
                raise ConfigError(
                    f"--loss: unknown loss {name!r}; expected default or one of "
                    f"{', '.join(_metrics.LOSSES)}"
                )
            try:
                weight = float(w) if w else 1.0
            except ValueError:
                raise ConfigError(f"--loss: weight of {name} must be a number, got {w!r}") from None
            if not (math.isfinite(weight) and weight > 0):
                raise ConfigError(f"--loss: weight of {name} must be > 0 and finite, got {w!r}")
            weights.append((name, weight))
        return cls(tuple(weights), normalise=len(weights) > 1)

    def terms(self, traj: Trajectory) -> dict:
        return {name: _metrics.LOSSES[name](traj) for name, _ in self.weights}

    def combine(self, terms: Mapping, scales: Mapping | None) -> jax.Array:
        total = 0.0
        for name, w in self.weights:
            total = total + w * terms[name] / (scales[name] if scales else 1.0)
        return total

    @property
    def label(self) -> str:
        return " + ".join(
            f"{w:g} {n}" + (" (normalised)" if self.normalise else "") for n, w in self.weights
        )


# Tracking against effort beyond pre-tension: higher gains track better but work harder.
DEFAULT_OBJECTIVE = Objective((("tracking_mse_mm2", 1.0), ("active_effort", 1.0)))


# ------------------------------------------------------------------ parameter vector
@dataclasses.dataclass(frozen=True)
class ParamSpace:
    """Flat optimisation vector z for the parameters at `paths`."""

    paths: tuple[str, ...]
    shapes: tuple[tuple[int, ...], ...]
    log: tuple[bool, ...]
    scales: tuple[float, ...]

    @classmethod
    def build(cls, params: Params, paths: Sequence[str], raw: bool = False) -> ParamSpace:
        """Log space for positive parameters, scaled otherwise; `raw`: z = theta."""
        if not paths:
            raise ConfigError("--wrt: name at least one parameter")
        shapes, log, scales = [], [], []
        for path in paths:
            value = np.asarray(get_param(params, path))
            positive = _spec(path).check in (">0", ">=0") and (value > 0).all()
            shapes.append(value.shape)
            log.append(bool(positive) and not raw)
            mag = float(np.abs(value).max()) if value.size else 0.0
            scales.append(1.0 if positive or raw else (mag or ZERO_SCALE))
        return cls(tuple(paths), tuple(shapes), tuple(log), tuple(scales))

    @property
    def size(self) -> int:
        return sum(math.prod(s) for s in self.shapes)

    @property
    def offsets(self) -> list[int]:
        """Where each parameter's entries start in z, after the first (for `jnp.split`)."""
        return list(np.cumsum([math.prod(s) for s in self.shapes])[:-1])

    def to_z(self, params: Params) -> jax.Array:
        parts = []
        for path, log, scale in zip(self.paths, self.log, self.scales):
            v = jnp.ravel(get_param(params, path))
            parts.append(jnp.log(v) if log else v / scale)
        return jnp.concatenate(parts)

    def values(self, z) -> list[jax.Array]:
        out, i = [], 0
        for shape, log, scale in zip(self.shapes, self.log, self.scales):
            n = math.prod(shape)
            piece = z[i : i + n].reshape(shape)
            out.append(jnp.exp(piece) if log else piece * scale)
            i += n
        return out

    def apply(self, params: Params, z) -> Params:
        for path, value in zip(self.paths, self.values(z)):
            params = set_param(params, path, value)
        return params


def choose_mode(mode: str, n: int) -> str:
    if mode not in MODES:
        raise ConfigError(f"--mode: expected one of {', '.join(MODES)}, got {mode!r}")
    if mode == "auto":
        return "forward" if n <= FORWARD_MAX_PARAMS else "reverse"
    return mode


@functools.cache
def _terms_fn(options: Options, objective: Objective):
    return jax.jit(lambda params: objective.terms(rollout(params, options)))


def loss_scales(config: Config, objective: Objective) -> dict | None:
    """Each loss term at `config` (the normalisers of a normalised objective)."""
    if not objective.normalise:
        return None
    args = (config.params,)
    exe = cache.compiled(
        "loss_terms", _terms_fn(config.options, objective), args, static=(config.options, objective)
    )
    scales = {k: float(v) for k, v in exe(*args).items()}
    for k, v in scales.items():
        if not (v > 0 and math.isfinite(v)):
            raise ConfigError(f"--loss: {k} is {v} at the start; cannot normalise by it")
    return scales


def _scales_arg(scales) -> dict:
    """Normalisers as a traced argument ({} for none), so new ones never recompile."""
    return {k: jnp.asarray(v, jnp.float64) for k, v in (scales or {}).items()}


def objective_fn(options: Options, space: ParamSpace, objective: Objective, mode: str):
    """(z, params, scales) -> (J, terms), for `jax.value_and_grad`/`jax.jacfwd` in z."""

    def fn(z, params, scales):
        traj = rollout(space.apply(params, z), options, mode=mode)
        terms = objective.terms(traj)
        return objective.combine(terms, scales), terms

    return fn


@functools.cache
def _gradient_fn(options: Options, space: ParamSpace, objective: Objective, mode: str):
    """jit((z, params, scales) -> (J, dJ/dz, terms)) in the AD mode `mode`."""
    fn = objective_fn(options, space, objective, mode)
    if mode == "forward":

        def value_grad(z, params, scales):
            grad, terms = jax.jacfwd(fn, has_aux=True)(z, params, scales)
            return objective.combine(terms, scales), grad, terms
    else:

        def value_grad(z, params, scales):
            (value, terms), grad = jax.value_and_grad(fn, has_aux=True)(z, params, scales)
            return value, grad, terms

    return jax.jit(value_grad)


def compiled_gradient(config: Config, space: ParamSpace, objective: Objective, mode: str, scales):
    """The compiled (z, params, scales) -> (J, dJ/dz, terms) for `config`, through the
    cache of compiled programs (`jaxphal.cache`)."""
    args = (space.to_z(config.params), config.params, _scales_arg(scales))
    return cache.compiled(
        f"gradient_{mode}",
        _gradient_fn(config.options, space, objective, mode),
        args,
        static=(config.options, space, objective, mode),
    )


def value_and_grad(config: Config, wrt: Sequence[str], objective: Objective, mode: str = "auto"):
    """Objective J and dJ/dtheta for the raw parameters theta at the paths `wrt`.

    Returns (J, {path: gradient, shaped like the parameter}, mode used, loss terms).
    Forward mode (`jax.jacfwd`) for up to FORWARD_MAX_PARAMS numbers, else reverse.
    """
    config = Config(config.params, dataclasses.replace(config.options, energy=False))
    space = ParamSpace.build(config.params, wrt, raw=True)
    mode = choose_mode(mode, space.size)
    scales = loss_scales(config, objective)
    z = space.to_z(config.params)
    value, grad, terms = compiled_gradient(config, space, objective, mode, scales)(
        z, config.params, _scales_arg(scales)
    )
    grads = [g.reshape(shape) for g, shape in zip(jnp.split(grad, space.offsets), space.shapes)]
    return value, dict(zip(space.paths, grads)), mode, terms


# ------------------------------------------------------------------ tuning
def _names(space: ParamSpace) -> list[str]:
    names = []
    for path, shape in zip(space.paths, space.shapes):
        n = math.prod(shape)
        if shape == ():
            names.append(path)
        else:
            names += [f"{path}[{','.join(map(str, np.unravel_index(i, shape)))}]" for i in range(n)]
    return names


# What `tune` (and `jaxphal tune`) writes into its output directory.
TUNE_OUTPUTS = ("history.csv", "best.toml", "summary.json", "loss_curve.png", "tip_paths.png")


def tune(
    config: Config,
    wrt: Sequence[str],
    objective: Objective,
    steps: int,
    out,
    *,
    lr: float = 0.05,
    clip: float = 1.0,
    mode: str = "auto",
    progress: bool = True,
    source: str = "",
) -> dict:
    """Adam on z (log-parameters for positive ones) with global-norm clipping.

    After every step `out/history.csv` and `out/best.toml` (a complete config that
    `jaxphal simulate` runs) are rewritten atomically, so an interruption or a
    non-finite loss loses nothing; the run then stops with `TuningStopped`.
    Returns the run's summary (also written to `out/summary.json`).
    """
    import optax
    from tqdm import tqdm

    from ._config import dumps
    from .files import clear_outputs, csv_text, write_atomic, write_json

    if steps < 1:
        raise ConfigError(f"--steps: must be >= 1, got {steps}")
    if not (lr > 0 and math.isfinite(lr)):
        raise ConfigError(f"--lr: must be > 0, got {lr}")
    if not (clip > 0 and math.isfinite(clip)):
        raise ConfigError(f"clip: must be > 0 (a global gradient norm), got {clip}")
    work = Config(config.params, dataclasses.replace(config.options, energy=False))
    space = ParamSpace.build(work.params, wrt)
    mode = choose_mode(mode, space.size)
    scales = loss_scales(work, objective)
    gradient = compiled_gradient(work, space, objective, mode, scales)
    scales_arg = _scales_arg(scales)

    def step_fn(z):
        value, grad, terms = gradient(z, work.params, scales_arg)
        return value, terms, grad

    opt = optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr))
    z = space.to_z(work.params)
    state = opt.init(z)
    names = _names(space)
    terms_names = [n for n, _ in objective.weights]
    header = ["step", "loss", *terms_names, *names, "grad_norm"]
    rows, best, stopped = [], None, None

    def values_of(z):
        return np.concatenate([np.ravel(np.asarray(v)) for v in space.values(z)])

    out = _ensure_dir(out)
    clear_outputs(out, TUNE_OUTPUTS)  # nothing of an earlier run survives
    bar = tqdm(range(steps), desc="tune", disable=not progress)
    for step in bar:
        try:
            value, terms, grad = step_fn(z)
            value, grad = float(value), np.asarray(grad)
        except eqx.EquinoxRuntimeError as e:  # a check inside the solve or its AD fired
            value, grad = math.nan, None
            failure = runtime_reason(e)
        if grad is None:
            rows.append([step, value, *(math.nan for _ in terms_names), *values_of(z), math.nan])
            write_atomic(out / "history.csv", csv_text(header, rows))
            stopped = f"step {step}: the solve failed inside the gradient ({failure})"
            break
        rows.append(
            [
                step,
                value,
                *(float(terms[n]) for n in terms_names),
                *values_of(z),
                float(np.linalg.norm(grad)),
            ]
        )
        if not (math.isfinite(value) and np.isfinite(grad).all()):
            write_atomic(out / "history.csv", csv_text(header, rows))
            stopped = (
                f"step {step}: non-finite {'loss' if not math.isfinite(value) else 'gradient'}"
                " (the solve failed or diverged at these parameters)"
            )
            break
        if best is None or value < best[0]:
            best = (value, z)
            tuned = Config(space.apply(config.params, z), config.options)
            write_atomic(
                out / "best.toml",
                dumps(
                    tuned,
                    header=(
                        f"Tuned by `jaxphal tune` from {source or 'a config'}: step {step}, "
                        f"objective {objective.label} = {value:.6g}"
                    ),
                ),
            )
        write_atomic(out / "history.csv", csv_text(header, rows))
        bar.set_postfix(loss=f"{value:.4g}")
        updates, state = opt.update(jnp.asarray(grad), state, z)
        z = optax.apply_updates(z, updates)
    initial = rows[0][1]
    summary = {
        "objective": objective.label,
        "wrt": list(space.paths),
        "mode": mode,
        "steps_run": len(rows),
        "initial_loss": initial,
        "best_loss": best[0] if best else None,
        "improvement": (1 - best[0] / initial) if best and initial else None,
        "initial_terms": {n: rows[0][2 + i] for i, n in enumerate(terms_names)},
        "initial": dict(zip(names, rows[0][2 + len(terms_names) : -1])),
        "best": dict(zip(names, values_of(best[1]).tolist())) if best else None,
        "stopped": stopped,
    }
    write_json(out / "summary.json", summary)
    from ._figures import loss_curve

    loss_curve(np.asarray([r[1] for r in rows]), out / "loss_curve.png", objective.label)
    if best is not None:
        summary["best_config"] = Config(space.apply(config.params, best[1]), config.options)
    if stopped:
        raise TuningStopped(f"{stopped}; best-so-far kept in {out}/best.toml")
    return summary


def runtime_reason(e: Exception) -> str:
    """One line for an `eqx.EquinoxRuntimeError` raised inside a solve or its AD."""
    text = str(e)
    for phrase in ("non-finite", "maximum number of", "singular"):
        for line in text.splitlines():
            if phrase in line:
                return line.strip().rstrip(".")
    return "a runtime check inside the solve failed"


class TuningStopped(RuntimeError):
    """A tuning run stopped early (non-finite loss or gradient); outputs are on disk."""


def _ensure_dir(out):
    from pathlib import Path

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return out


# ------------------------------------------------------------------ sensitivities
SENSITIVITY_METRICS = ("tracking_mse_mm2", "peak_force", "effort")
_TASK_SECTIONS = ("trajectory", "command", "sim")  # not physical/controller parameters


def sensitivity_paths(params: Params) -> list[str]:
    """The physical and controller parameters that `params` uses: every traced one but
    the task's (trajectory, command, sim) and the drive of the other kind of path."""
    from ._config import TRACED

    kind = params.path.kind
    out = []
    for path in TRACED:
        section, key = path.split(".")
        choices = SCHEMA[section][key].choices
        if section not in _TASK_SECTIONS and (not choices or kind in choices):
            out.append(path)
    return out


def _used(params: Params, path: str) -> np.ndarray:
    """Mask of the entries of the leaf at `path` that the model reads: all but the
    padded via slots (rows of `mtu.via` past an MTU's `via_count`)."""
    shape = np.shape(get_param(params, path))
    if path != "mtu.via":
        return np.ones(shape, bool)
    slot = np.arange(shape[1])[None, :, None] < np.array(params.mtu.via_count)[:, None, None]
    return np.broadcast_to(slot, shape)


def sensitivities(config: Config, metrics: Sequence[str] = SENSITIVITY_METRICS):
    """d metric / d parameter and the elasticity d log metric / d log parameter of each
    metric with respect to every physical and controller parameter the model reads
    (`sensitivity_paths`, padded via slots left out; per-MTU gains MTU by MTU, see
    `jaxphal._config.per_mtu`), in reverse mode: one backward pass per metric. Returns
    (one row per parameter component, metric values)."""
    work = Config(config.params, dataclasses.replace(config.options, energy=False))
    paths = sensitivity_paths(work.params)
    space = ParamSpace.build(work.params, paths)
    thetas = [get_param(work.params, p) for p in paths]
    used = np.concatenate([np.ravel(_used(work.params, p)) for p in paths])

    def metric_vector(thetas):
        params = work.params
        for path, value in zip(paths, thetas):
            params = set_param(params, path, value)
        traj = rollout(params, work.options, mode="reverse")
        return jnp.stack([_metrics.LOSSES[m](traj) for m in metrics])

    values = jax.jit(metric_vector)(thetas)
    jac = jax.jit(jax.jacrev(metric_vector))(thetas)  # list over paths of (n_metrics, *shape)
    rows = []
    names = _names(space)
    flat_theta = np.concatenate([np.ravel(np.asarray(t)) for t in thetas])
    flat_jac = np.concatenate([np.asarray(j).reshape(len(metrics), -1) for j in jac], axis=1)
    for k in np.nonzero(used)[0]:
        row = {"parameter": names[k], "value": float(flat_theta[k])}
        for i, m in enumerate(metrics):
            d = float(flat_jac[i, k])
            row[f"d_{m}"] = d
            row[f"elasticity_{m}"] = d * flat_theta[k] / float(values[i]) if values[i] else 0.0
        rows.append(row)
    return rows, {m: float(v) for m, v in zip(metrics, values)}
