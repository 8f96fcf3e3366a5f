"""The JAX-native functional environments (gymnax `Environment` API).

    env = PhalangeTrack()
    params = env.default_params                    # EnvParams, a PyTree
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

Everything is pure and jit-/vmap-able; `EnvParams` leaves (physics, control interval,
reward weights, task ranges) are traced, so they can differ per environment of a batch
without recompiling. `step` resets automatically when an episode ends; the observation
it returns is then the new episode's first, and `info["final_observation"]` holds the
last one of the episode that ended (`step_env` is the step without the reset).

The agent replaces the paper's virtual CNS: it sees the real phalange and the desired
motion and sets the four activation forces F_CF,i = F_max a_i, a_i in [0, 1] (clipped).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, PRNGKeyArray

import jaxphal
from jaxphal import Params
from jaxphal import plant as phys
from jaxphal.cache import compiled

from . import _tasks as tasks

# Termination reasons, info["termination_reason"] (0: none).
REASONS = (
    "none", "non_finite", "tendon_force", "tendon_slack", "tendon_length", "joint", "joint_range"
)  # fmt: skip
PREVIEW = (0.05, 0.1, 0.2)  # look-ahead of the desired tip in the observation [s]


def obs_layout(n_mtu: int) -> dict[str, slice]:
    """Where each block of a phalange env's observation lies, for `n_mtu` MTUs
    (`PhalangeEnv.observe`)."""
    sizes = dict(rot=6, omega=3, tip=3, tip_vel=3, length=n_mtu, length_rate=n_mtu)
    sizes.update(force=n_mtu, desired=3, desired_vel=3, preview=3 * len(PREVIEW))
    sizes.update(last_action=n_mtu, phase=1)
    return _slices(sizes)


def _slices(sizes: dict[str, int]) -> dict[str, slice]:
    ends = dict(zip(sizes, itertools.accumulate(sizes.values())))
    return {k: slice(ends[k] - sizes[k], ends[k]) for k in sizes}


OBS_SIZE = obs_layout(4)["phase"].stop  # the phalange envs' (4 MTUs)
OBS_LIMIT = 100.0
# Observation scales: every entry is O(1) in normal operation.
_POS, _VEL, _OMEGA, _LEN, _LEN_RATE = 0.01, 0.05, 2.0, 0.005, 0.02  # m, m/s, rad/s, m, m/s


class EnvParams(eqx.Module):
    """Everything an episode depends on; every leaf is a traced array.

    physics: jaxphal model parameters (the `path`, `controller` and `drive` sections are
      used only by the PD CNS baseline); plant0: the equilibrium every episode starts
      from and a0 the activations that hold it (`PhalangeEnv.start`); dt: control
      interval [s]; horizon: episode length [s]; f_max: activation force at a = 1 [N];
      w_effort: effort weight [error unit per unit of sum a_i^2]; error_cap: the most
      error a step is charged (the task's unit: mm of tip error, deg of posture
      error), and with the most effort what a terminated episode is charged per second
      left (`termination_rate`); limits: divergence thresholds, and joint_range, the
      joint displacements theta_k a real limb can take (the model has no joint limits).

    Variants (all traced; the defaults leave them off): obs_noise, the standard
    deviation of Gaussian noise on the observation's sensory blocks (in their O(1)
    units); delay, control steps by which those blocks lag the plant (at most the env's
    `max_delay`); strength, one factor per MTU on f_max (weakness: < 1); randomise,
    per-episode draws of the real plant's masses, K_SE and attachment points
    (`Randomisation`).
    """

    physics: Params
    plant0: phys.Plant
    a0: Float[Array, " n"]
    dt: Float[Array, ""]
    horizon: Float[Array, ""]
    f_max: Float[Array, ""]
    w_effort: Float[Array, ""]
    error_cap: Float[Array, ""]
    max_force: Float[Array, ""]  # [N] SE force above which the state has diverged
    max_slack: Float[Array, ""]  # [m] SE slack beyond which the free end has flown off
    length_range: Float[Array, 2]  # tendon length / upright length must stay inside
    max_joint: Float[Array, ""]  # [m] joint gap (a base O11 from its parent's tip)
    joint_range: Float[Array, "2 N 3"]  # [rad] lo, hi of each theta_k axis (+-inf: none)
    obs_noise: Float[Array, ""]  # std of the sensory blocks' noise [their O(1) units]
    delay: Int[Array, ""]  # [control steps] the sensory blocks lag the plant
    strength: Float[Array, " n"]  # factor on f_max per MTU (1: intact)
    randomise: Randomisation
    ranges: tasks.TrackRanges | tasks.ReachRanges


class Randomisation(eqx.Module):
    """Per-episode draws of the real plant's physical parameters, each uniform in its
    range (the defaults, (1, 1) and 0, draw nothing). The PD CNS baseline keeps the
    nominal physics: its internal model does not know the draw."""

    mass: Float[Array, 2]  # factor range on each segment's mass (one draw per segment)
    kse: Float[Array, 2]  # factor range on K_SE (one draw per MTU)
    attachment: Float[Array, ""]  # [m] most offset of each coordinate of every origin,
    # via point and insertion (body coordinates of its segment): the moment arms


class Draw(eqx.Module):
    """One episode's `Randomisation` draw: factors and attachment offsets [m]."""

    mass: Float[Array, " N"]
    kse: Float[Array, " n"]
    origins: Float[Array, "n 3"]
    via: Float[Array, "n v 3"]
    insertions: Float[Array, "n 3"]


class EnvState(eqx.Module):
    plant: phys.Plant
    task: tasks.Task
    t: Float[Array, ""]  # time since the episode started [s]
    steps: Int[Array, ""]
    last_action: Float[Array, " n"]  # a in [0, 1]^n, as applied
    rest_length: Float[Array, " n"]  # tendon lengths at the start [m]
    draw: Draw  # this episode's physical parameters (`plant_physics`)
    sensed: Float[Array, "d s"]  # the sensory blocks of the last max_delay + 1 steps, newest first


def plant_physics(state: EnvState, params: EnvParams) -> Params:
    """The real plant's physics in this episode: `params.physics` with the episode's
    `Draw` applied (the nominal physics where `params.randomise` draws nothing)."""
    ph, d = params.physics, state.draw
    mass = ph.phalange.mass * jnp.reshape(d.mass, jnp.shape(ph.phalange.mass))
    m = ph.mtu
    return eqx.tree_at(
        lambda p: (p.phalange.mass, p.mtu.kse, p.mtu.origins, p.mtu.via, p.mtu.insertions),
        ph,
        (mass, m.kse * d.kse, m.origins + d.origins, m.via + d.via, m.insertions + d.insertions),
    )


# EnvParams defaults (SI units; error_cap in mm of tip error).
_DEFAULTS = dict(
    dt=0.01,
    horizon=6.0,
    f_max=0.05,
    w_effort=1.0,
    error_cap=80.0,
    max_force=1.0,
    max_slack=0.005,
    length_range=(0.5, 1.6),
    max_joint=0.001,
    joint_range=None,  # no limit
    obs_noise=0.0,
    delay=0,
    strength=1.0,
    randomise={},
)
# EnvParams values that must be positive (the rest: >= 0, length_range, randomise).
_POSITIVE = (
    "dt", "horizon", "f_max", "error_cap", "max_force", "max_slack", "max_joint", "strength"
)  # fmt: skip
_RANDOMISE = dict(mass=(1.0, 1.0), kse=(1.0, 1.0), attachment=0.0)


def _bad(key, rule, value):
    raise ValueError(f"make_params: {key}: must be {rule}, got {value!r}")


def _check_ranges(ranges) -> None:
    """One-line ValueErrors naming the field of a task's ranges (`default_ranges`):
    finite, each (lo, hi) with lo <= hi, durations that a path divides by > 0."""
    fields = {f.name: np.asarray(getattr(ranges, f.name)) for f in dataclasses.fields(ranges)}
    for key, a in fields.items():
        if not np.isfinite(a).all():
            _bad(f"ranges.{key}", "finite", a.tolist())
        if a.shape == (2,) and not a[0] <= a[1]:
            _bad(f"ranges.{key}", "(lo, hi) with lo <= hi", a.tolist())
    probs = fields.get("kind_probs")
    if probs is not None and ((probs < 0).any() or not probs.sum() > 0):
        _bad("ranges.kind_probs", ">= 0 with a positive sum", probs.tolist())
    if "low" in fields and not (fields["low"] <= fields["high"]).all():
        _bad("ranges.low", "<= ranges.high entry by entry", fields["low"].tolist())
    for key, positive in (("rise", True), ("fall", True), ("t_start", False), ("dwell", False)):
        a = fields.get(key)
        if a is not None and not (a[0] > 0 if positive else a[0] >= 0):
            rule = f"(lo, hi) with lo {'>' if positive else '>='} 0 [s]"
            _bad(f"ranges.{key}", rule, a.tolist())


def _check_env_values(values: dict, max_delay: int, n_mtu: int) -> None:
    """One-line ValueErrors naming the EnvParams field, as the config's checks do."""
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(values)):
        return  # traced (under jit or vmap): check before tracing
    values = dict(values)
    _check_ranges(values.pop("ranges"))
    if np.shape(values["strength"]) not in ((), (n_mtu,)):
        _bad("strength", f"one factor or one per MTU ({n_mtu})", values["strength"])
    randomise = values.pop("randomise")
    joint_range = values.pop("joint_range")
    if joint_range is not None:
        a = np.asarray(joint_range, dtype=float)
        if a.ndim == 0 or len(a) != 2 or np.isnan(a).any() or not (a[0] < a[1]).all():
            _bad("joint_range", "(lo, hi) [rad], lo < hi per axis (+-inf: no limit)", joint_range)
    unknown = set(randomise) - set(_RANDOMISE)
    if unknown:
        _bad("randomise", f"a dict of {', '.join(_RANDOMISE)}", sorted(unknown)[0])
    for key, value in {**values, **{f"randomise.{k}": v for k, v in randomise.items()}}.items():
        a = np.asarray(value, dtype=float)
        if not np.isfinite(a).all():
            _bad(key, "finite", value)
        if key in _POSITIVE and not (a > 0).all():
            _bad(key, "> 0", value)
    for key in ("w_effort", "obs_noise"):
        if float(values[key]) < 0:
            _bad(key, ">= 0", values[key])
    delay = values["delay"]
    if not (float(delay).is_integer() and 0 <= delay <= max_delay):
        _bad("delay", f"a whole number of control steps in [0, max_delay = {max_delay}]", delay)
    for key in ("mass", "kse"):
        lo, hi = (float(x) for x in np.broadcast_to(randomise.get(key, (1.0, 1.0)), 2))
        if not 0 < lo <= hi:
            _bad(f"randomise.{key}", "(lo, hi) with 0 < lo <= hi", randomise[key])
    if float(randomise.get("attachment", 0.0)) < 0:
        _bad("randomise.attachment", ">= 0 [m]", randomise["attachment"])
    lengths = np.asarray(values["length_range"], dtype=float)
    if lengths.shape != (2,) or not 0 < lengths[0] < 1 < lengths[1]:
        _bad("length_range", "(lo, hi) with 0 < lo < 1 < hi", values["length_range"])
    if float(values["horizon"]) < float(values["dt"]):
        _bad("horizon", f">= dt = {values['dt']}", values["horizon"])


def _joint_range(value, n_segment: int) -> Float[Array, "2 N 3"]:
    """`joint_range` as (lo, hi) per joint axis [rad]: None is no limit; a (2,) pair,
    (2, 3) per axis or (2, N, 3) per joint and axis."""
    a = np.array([-np.inf, np.inf]) if value is None else np.asarray(value, dtype=float)
    a = a.reshape((2,) + (1,) * (3 - a.ndim) + a.shape[1:])
    try:
        return jnp.asarray(np.broadcast_to(a, (2, n_segment, 3)), dtype=jnp.float64)
    except ValueError:
        raise ValueError(
            f"make_params: joint_range: must be (lo, hi), each a scalar, (3,) or "
            f"({n_segment}, 3), got shape {np.shape(value)}"
        ) from None


@functools.cache
def _default_physics(config: str) -> Params:
    return jaxphal.load_config(config).params


def settle(
    physics: Params, f_cf, dt=0.01, seconds: float = 10.0, n_sub: int = 2, y0=None
) -> phys.Plant:
    """The equilibrium of the activation forces `f_cf` [N] (scalar or per MTU) held:
    from `y0` (default: rest) for `seconds` (docs/model.md Sec. 8: the PE elements
    settle in ~6 s), with the env's own integrator so it is a fixed point of the
    discrete dynamics. Run once per physics (the default params cache it), never per
    reset; compiled once per `dt`, `seconds` and `n_sub` through jaxphal's cache of
    compiled programs."""
    static = (float(dt), float(seconds), int(n_sub))
    fn = _settle_fn(*static)
    y0 = phys.rest(physics) if y0 is None else y0
    args = (physics, jnp.broadcast_to(jnp.asarray(f_cf, jnp.float64), (physics.n_mtu,)), y0)
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(args)):
        return fn(*args)
    return compiled("env_settle", fn, args, static=static)(*args)


@functools.cache
def _settle_fn(dt: float, seconds: float, n_sub: int):
    def run(physics, f, y0):
        def body(y, _):
            return phys.advance(y, f, physics, dt, n_sub), None

        return jax.lax.scan(body, y0, None, length=int(round(seconds / dt)))[0]

    return jax.jit(run)


def hold(
    physics: Params, kp=1000.0, rd=5.0, dt=0.001, seconds: float = 10.0
) -> tuple[phys.Plant, Array]:
    """The rest posture held by MTCs: from rest, F_CF = max(0, K_P (L - L_0) + R_D L' +
    F_PT) per MTU (eq. 17 with the virtual chain at rest, its tendon lengths L_0) at a
    zero-order hold of `dt` [s], for `seconds`. Returns the plant and the F_CF [N] it
    ends on, which hold it (for a chain, where equal pre-tensions do not balance the
    joints). The default gains K_P [N/m], R_D [N s/m] settle the finger to rest
    (angular speeds ~1e-9 rad/s after 10 s; the paper's K_P = 6.7e3 keeps a small limit
    cycle at this hold). Compiled once per `dt` and `seconds` through jaxphal's cache."""
    static = (float(dt), float(seconds))
    fn = _hold_fn(*static)
    args = (physics, jnp.asarray(kp, jnp.float64), jnp.asarray(rd, jnp.float64))
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(args)):
        return fn(*args)
    return compiled("env_hold", fn, args, static=static)(*args)


@functools.cache
def _hold_fn(dt: float, seconds: float):
    def run(physics, kp, rd):
        y0 = phys.rest(physics)
        rest_length = phys.readout(y0, physics).length
        pretension = physics.controller.pretension

        def body(y, _):
            r = phys.readout(y, physics)
            f = jnp.maximum(kp * (r.length - rest_length) + rd * r.length_rate + pretension, 0.0)
            return phys.advance(y, f, physics, dt, 1), f

        y, f = jax.lax.scan(body, y0, None, length=int(round(seconds / dt)))
        return y, f[-1]

    return jax.jit(run)


MAX_SUBSTEPS = 10_000  # per control interval (`PhalangeEnv.at_interval`)


@dataclasses.dataclass(frozen=True)
class PhalangeEnv:
    """Base class: the plant, observation, reward and termination shared by the tasks.

    Static settings (changing them recompiles): `n_sub`, ROS2 substeps per control
    interval, `n_jac`, Jacobians formed per interval (`jaxphal.plant.advance`), and
    `max_delay`, the longest sensory delay `EnvParams.delay` may ask for [control steps].
    """

    n_sub: int = 2
    n_jac: int = 1
    max_delay: int = 10
    config: str = "circumduction"  # physics (a shipped case): joint free about X0 and Z0

    name = "PhalangeEnv"
    defaults = {}  # the task's EnvParams defaults, where they differ from _DEFAULTS
    kinds = ()  # the motion kinds `params_for` can pick (a class attribute)

    def __post_init__(self):
        for key, low in (("n_sub", 1), ("n_jac", 1), ("max_delay", 0)):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
                raise ValueError(f"{key}: must be an integer >= {low}, got {value!r}")
        if self.n_sub % self.n_jac:
            raise ValueError(f"n_jac: must divide n_sub = {self.n_sub}, got {self.n_jac}")

    @classmethod
    def default_dt(cls) -> float:
        """The control interval [s] of `default_params`."""
        return {**_DEFAULTS, **cls.defaults}["dt"]

    @classmethod
    def at_interval(cls, dt: float, **static):
        """The env for a control interval of `dt` [s] (give it `make_params(dt=dt)`) with
        the substeps of the default interval (`n_sub` of `cls(**static)` over
        `default_dt`) and a Jacobian at least as often: n_sub = dt / substep, a whole
        number up to `MAX_SUBSTEPS`, and n_jac the fewest divisors of n_sub that do it."""
        base = cls(**static)
        ratio = float(dt) / cls.default_dt()
        n_sub = round(ratio * base.n_sub) if math.isfinite(ratio) else 0
        if not (1 <= n_sub <= MAX_SUBSTEPS and abs(ratio * base.n_sub - n_sub) < 1e-9):
            substep = 1e3 * cls.default_dt() / base.n_sub
            raise ValueError(
                f"dt: must be a whole multiple of {cls.name}'s {substep:g} ms substep, at "
                f"most {MAX_SUBSTEPS} of them, got {dt!r}"
            )
        need = ratio * base.n_jac - 1e-9
        n_jac = next(d for d in range(1, n_sub + 1) if n_sub % d == 0 and d >= need)
        return dataclasses.replace(base, n_sub=n_sub, n_jac=n_jac)

    # ------------------------------------------------------------------ params
    def default_ranges(self):
        raise NotImplementedError

    def sample_task(self, key, ranges) -> tasks.Task:
        raise NotImplementedError

    @property
    def default_params(self) -> EnvParams:
        return _default_params(self)

    def make_params(self, physics: Params | None = None, **overrides) -> EnvParams:
        """EnvParams for `physics` (default: the shipped case `config`), settled once."""
        physics = _default_physics(self.config) if physics is None else physics
        f = lambda x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
        values = dict(_DEFAULTS, **self.defaults, ranges=self.default_ranges())
        unknown = set(overrides) - set(values)
        if unknown:
            raise TypeError(f"make_params: unknown parameter {sorted(unknown)[0]!r}")
        if physics.n_mtu != self.num_actions:  # the spaces follow the env's config
            raise ValueError(
                f"make_params: physics has {physics.n_mtu} MTUs, the env's config "
                f"{self.config!r} has {self.num_actions} (its num_actions and obs_size)"
            )
        values.update(overrides)
        if isinstance(values["randomise"], Randomisation):
            values["randomise"] = {k: getattr(values["randomise"], k) for k in _RANDOMISE}
        _check_env_values(values, self.max_delay, physics.n_mtu)
        ranges = values.pop("ranges")
        joint_range = _joint_range(values.pop("joint_range"), physics.n_segment)
        randomise = Randomisation(
            **{k: f(v) for k, v in (_RANDOMISE | values.pop("randomise")).items()}
        )
        values["strength"] = jnp.broadcast_to(f(values["strength"]), (physics.n_mtu,))
        delay = jnp.asarray(values.pop("delay"), jnp.int32)
        plant0, f0 = self.start(physics, float(values["dt"]))
        return EnvParams(
            physics=physics,
            plant0=plant0,
            a0=f0 / (f(values["f_max"]) * values["strength"]),
            ranges=ranges,
            randomise=randomise,
            delay=delay,
            joint_range=joint_range,
            **{k: f(v) for k, v in values.items()},
        )

    def start(self, physics: Params, dt: float) -> tuple[phys.Plant, Float[Array, " n"]]:
        """The start equilibrium and the activation forces F_CF [N] that hold it: the
        pre-tension F_PT on every MTU (`settle`), which holds the phalange upright."""
        f_pt = physics.controller.pretension
        return settle(physics, f_pt, dt=dt, n_sub=self.n_sub), jnp.full(physics.n_mtu, f_pt)

    def params_for(self, kind: str, physics: Params | None = None, **overrides) -> EnvParams:
        """Default params with one motion kind only (one of `kinds`)."""
        if kind not in self.kinds:
            raise ValueError(f"kind: expected one of {self.kinds}, got {kind!r}")
        probs = [1.0 if k == kind else 0.0 for k in self.kinds]
        return self.make_params(physics, ranges=self.default_ranges(probs), **overrides)

    # ------------------------------------------------------------------ spaces
    @property
    def num_actions(self) -> int:
        """One activation per MTU of the env's physics (`config`)."""
        return _default_physics(self.config).n_mtu

    def obs_layout(self) -> dict[str, slice]:
        """Where each block of the observation lies (see `observe`)."""
        return obs_layout(self.num_actions)

    @property
    def obs_size(self) -> int:
        return self.obs_layout()["phase"].stop

    def termination_rate(self, params: EnvParams) -> Float[Array, ""]:
        """The most a step can cost per second [mm]: the error cap plus the effort weight
        times the effort at a = 1 on every MTU. A terminated step is charged it for itself
        and for every step of the horizon left."""
        return params.error_cap + params.w_effort * params.physics.n_mtu

    @staticmethod
    def num_steps(params: EnvParams) -> Int[Array, ""]:
        """Control intervals per episode, round(horizon / dt) (at least 1), traced."""
        return jnp.maximum(jnp.round(params.horizon / params.dt), 1.0).astype(jnp.int32)

    def draw(self, key: PRNGKeyArray, params: EnvParams) -> Draw:
        """An episode's draw of `params.randomise` (factors and offsets uniform)."""
        rnd, m = params.randomise, params.physics.mtu
        k_mass, k_kse, k_o, k_v, k_i = jax.random.split(key, 5)

        def factor(k, lohi, n):
            return lohi[0] + (lohi[1] - lohi[0]) * jax.random.uniform(k, (n,), jnp.float64)

        def offset(k, like):  # exactly zero where nothing is drawn
            u = jax.random.uniform(k, like.shape, jnp.float64, -1.0, 1.0)
            return jnp.where(rnd.attachment > 0, rnd.attachment * u, jnp.zeros_like(like))

        return Draw(
            factor(k_mass, rnd.mass, params.physics.phalange.n),
            factor(k_kse, rnd.kse, m.origins.shape[0]),
            offset(k_o, m.origins),
            offset(k_v, m.via),
            offset(k_i, m.insertions),
        )

    # ------------------------------------------------------------------ API
    def reset(self, key: PRNGKeyArray, params: EnvParams) -> tuple[Array, EnvState]:
        """First observation and state of a new episode: the task sampled from `key`,
        the physical parameters drawn (`draw`), the sensory history filled with the
        start."""
        task = self.sample_task(key, params.ranges)
        plant = params.plant0
        zero = jnp.zeros(())
        state = EnvState(
            plant,
            task,
            zero,
            jnp.zeros((), jnp.int32),
            params.a0,
            zero,
            self.draw(jax.random.fold_in(key, 1), params),
            jnp.zeros((self.max_delay + 1, 0)),
        )
        r = phys.readout(plant, plant_physics(state, params))
        state = eqx.tree_at(lambda s: s.rest_length, state, r.length)
        sensed = jnp.tile(self.sense(r, state, params), (self.max_delay + 1, 1))
        state = eqx.tree_at(lambda s: s.sensed, state, sensed)
        return self.observe(state, params, jax.random.fold_in(key, 2)), state

    def step(self, key: PRNGKeyArray, state: EnvState, action, params: EnvParams):
        """`step_env`, then a reset where the episode ended (gymnax auto-reset)."""
        obs, state_end, reward, terminated, truncated, info = self.step_env(
            key, state, action, params
        )
        obs_reset, state_reset = self.reset(key, params)
        done = terminated | truncated
        state = jax.tree_util.tree_map(
            lambda a, b: jax.lax.select(done, a, b), state_reset, state_end
        )
        info = dict(info, final_observation=obs)
        return jax.lax.select(done, obs_reset, obs), state, reward, terminated, truncated, info

    def step_env(self, key: PRNGKeyArray, state: EnvState, action, params: EnvParams):
        """Advance one control interval with a = clip(action, 0, 1) held constant: the
        activation forces F_CF = f_max strength a. `key` draws the observation's noise
        (None: none)."""
        a = jnp.clip(jnp.asarray(action, jnp.float64), 0.0, 1.0)
        physics = plant_physics(state, params)
        f_cf = params.f_max * params.strength * a
        plant = phys.advance(state.plant, f_cf, physics, params.dt, self.n_sub, self.n_jac)
        # (A non-finite action gives a non-finite plant: terminated, "non_finite".)
        # Time is the step count times dt (no drift from summing dt), and an episode is
        # truncated after exactly n_steps = round(horizon / dt) steps at any dt.
        steps = state.steps + 1
        t = steps.astype(params.dt.dtype) * params.dt
        a = jnp.where(jnp.isfinite(a), a, 0.0)  # what the observation reports
        new = eqx.tree_at(
            lambda s: (s.plant, s.t, s.steps, s.last_action), state, (plant, t, steps, a)
        )
        reason = self.divergence(new, params)
        terminated = reason > 0
        truncated = (steps >= self.num_steps(params)) & ~terminated
        error, errors = self.error(new, params)
        # A diverged plant is kept as it was, so nothing non-finite leaks out.
        new = jax.tree_util.tree_map(
            lambda a, b: jnp.where(terminated, a, b),
            eqx.tree_at(lambda s: (s.t, s.steps, s.last_action), state, (t, new.steps, a)),
            new,
        )
        now = self.sense(phys.readout(new.plant, physics), new, params)
        new = eqx.tree_at(lambda s: s.sensed, new, jnp.concatenate([now[None], new.sensed[:-1]]))
        effort = jnp.sum(a**2)
        # A step costs at most `termination_rate` (the error capped, a <= 1); a terminated
        # step is charged that rate for itself and for the rest of the horizon, so ending
        # an episode never scores better than the worst continuation.
        rate = self.termination_rate(params)
        step_cost = jnp.minimum(error, params.error_cap) + params.w_effort * effort
        left = jnp.maximum(self.num_steps(params) - steps, 0).astype(params.dt.dtype)
        reward = -params.dt * jnp.where(terminated, rate * (1.0 + left), step_cost)
        info = self._info(errors, terminated, effort, reason, t)
        obs = self.observe(new, params, None if key is None else jax.random.fold_in(key, 2))
        return obs, new, reward, terminated, truncated, info

    @staticmethod
    def _info(errors: dict, terminated, effort, reason, t) -> dict:
        return {
            **{k: jnp.where(terminated, jnp.nan, v) for k, v in errors.items()},
            "effort": effort,
            "termination_reason": reason,
            "t": t,
        }

    def info_like(self, state: EnvState, params: EnvParams) -> dict:
        """An `info` of `step_env`'s structure for `state`, without the step's plant
        (for `jax.eval_shape`: tracing a step costs seconds)."""
        errors = self.error(state, params)[1]
        effort = jnp.sum(state.last_action**2)
        return self._info(errors, False, effort, self.divergence(state, params), state.t)

    # ------------------------------------------------------------------ pieces
    def error(self, state: EnvState, params: EnvParams) -> tuple[Float[Array, ""], dict]:
        """The error a step is charged (in the unit of `error_cap`) and the errors
        `info` reports: here |tip - desired tip| [mm], info["tip_error_mm"]."""
        tip = phys.readout(state.plant, plant_physics(state, params)).tip
        error = jnp.sqrt(jnp.sum((tip - self.desired_tip(state.task, state.t, params)) ** 2))
        return error * 1e3, {"tip_error_mm": error * 1e3}

    def desired_tip(self, task, t, params: EnvParams) -> Float[Array, 3]:
        """The tip position [m] in {0} the reward asks for at time t (last segment's tip)."""
        return tasks.desired(task, t, params.physics.phalange.length)[0]

    def divergence(self, state: EnvState, params: EnvParams) -> Int[Array, ""]:
        """Index into `REASONS` of the first divergence test the state fails (0: none)."""
        y = state.plant
        finite = jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(y)])
        )
        safe = jax.tree_util.tree_map(lambda x: jnp.where(finite, x, 0.0), y)
        r = phys.readout(safe, plant_physics(state, params))
        ratio = r.length / state.rest_length
        tests = jnp.stack(
            [
                ~finite,
                jnp.any(r.f_se > params.max_force),
                jnp.any(safe.mtu.q_se < -params.max_slack),
                jnp.any((ratio < params.length_range[0]) | (ratio > params.length_range[1])),
                jnp.max(jnp.sqrt(jnp.sum(r.gap**2, axis=-1))) > params.max_joint,
                jnp.any((r.theta < params.joint_range[0]) | (r.theta > params.joint_range[1])),
            ]
        )
        return jnp.where(jnp.any(tests), jnp.argmax(tests) + 1, 0).astype(jnp.int32)

    def observe(self, state: EnvState, params: EnvParams, key=None) -> Float[Array, " obs"]:
        """Observation (obs_size,), float64, every block scaled to O(1) (for 4 MTUs):

        [0:6]   R[:, 0], R[:, 1] (orientation, 6-D)        [6:9]   omega / 2 rad/s
        [9:12]  (tip - upright tip) / 10 mm               [12:15] tip velocity / 0.05 m/s
        [15:19] (tendon length - start length) / 5 mm     [19:23] length rate / 0.02 m/s
        [23:27] MTU force F_SE / F_max                    [27:30] (desired - upright) / 10 mm
        [30:33] desired velocity / 0.05 m/s               [33:42] desired at +50, 100, 200 ms
        [42:46] last action a                             [46]    phase t / horizon

        The sensory blocks, [0:27], are those of `params.delay` steps ago, with Gaussian
        noise of standard deviation `params.obs_noise` drawn from `key` (None: none).
        Clipped to +-OBS_LIMIT (reached only in violent transients).
        """
        sensed = state.sensed[params.delay]
        if key is not None:
            noise = params.obs_noise * jax.random.normal(key, sensed.shape, sensed.dtype)
            sensed = jnp.where(params.obs_noise > 0, sensed + noise, sensed)
        parts = [
            sensed,
            *self._goal(state, params),
            state.last_action,
            (state.t / params.horizon)[None],
        ]
        return jnp.clip(jnp.concatenate(parts), -OBS_LIMIT, OBS_LIMIT)

    def sense(self, r: phys.Readout, state: EnvState, params: EnvParams) -> Float[Array, " s"]:
        """The observation's sensory blocks (`_sensors`) of the plant read out as `r`."""
        return jnp.concatenate(self._sensors(r, state, params))

    def _sensors(self, r: phys.Readout, state: EnvState, params: EnvParams) -> list:
        """The observation's plant blocks, rot to force (see `observe`)."""
        up = _rest_tip(params)
        return [
            r.rot[..., :, 0].ravel(),
            r.rot[..., :, 1].ravel(),
            r.omega.ravel() / _OMEGA,
            (r.tip - up) / _POS,
            r.tip_vel / _VEL,
            (r.length - state.rest_length) / _LEN,
            r.length_rate / _LEN_RATE,
            r.f_se / params.f_max,
        ]

    def _goal(self, state: EnvState, params: EnvParams) -> list:
        """The observation's task blocks: the desired tip, its velocity and preview."""
        ph, up = params.physics.phalange, _rest_tip(params)
        want, want_vel = tasks.desired(state.task, state.t, ph.length)
        preview = [self.desired_tip(state.task, state.t + d, params) for d in PREVIEW]
        return [(want - up) / _POS, want_vel / _VEL, *[(p - up) / _POS for p in preview]]


def _rest_tip(params: EnvParams) -> Float[Array, 3]:
    """The last segment's tip at rest [m], {0}."""
    ph = params.physics.phalange
    return ph.rest_bases()[-1] + ph.tip[-1]


@functools.cache
def _default_params(env: PhalangeEnv) -> EnvParams:
    return env.make_params()


@dataclasses.dataclass(frozen=True)
class PhalangeTrack(PhalangeEnv):
    """Follow a desired tip path: flexion-extension, adduction-abduction or
    circumduction, chosen per episode with randomised amplitude and timing; 6 s
    episodes (time-compressed; `paper_params` gives the paper's 60 s / 70 s timing)."""

    name = "PhalangeTrack"
    kinds = tasks.KIND_NAMES[:3]

    def default_ranges(self, kinds=(1.0, 1.0, 1.0)) -> tasks.TrackRanges:
        f = lambda *x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
        return tasks.TrackRanges(
            kind_probs=f(*kinds),
            amplitude=f(math.radians(15), math.radians(30)),
            **{k: f(*v) for k, v in tasks.TIMING.items()},
            radius=f(0.006, 0.010),
            rpm=f(12.0, 20.0),
        )

    def sample_task(self, key, ranges):
        return tasks.sample_track(key, ranges)

    def paper_params(self, kind: str, physics: Params | None = None, **overrides) -> EnvParams:
        """The paper's timing (Sec. 4): motion from 10 s, rise 10 s, dwell 20 s, fall
        10 s, amplitude pi/6, 60 s episodes; circumduction one 1 rpm cone of r_c = 10 mm
        in 70 s. (Episodes start settled, so the first 10 s are a plain hold.)"""
        p = self.params_for(
            kind, physics, horizon=70.0 if kind == "circumduction" else 60.0, **overrides
        )
        f = lambda *x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
        r = eqx.tree_at(
            lambda r: (r.amplitude, r.t_start, r.rise, r.dwell, r.fall, r.radius, r.rpm),
            p.ranges,
            (
                f(math.pi / 6, math.pi / 6),
                f(10.0, 10.0),
                f(10.0, 10.0),
                f(20.0, 20.0),
                f(10.0, 10.0),
                f(0.01, 0.01),
                f(1.0, 1.0),
            ),
        )
        return eqx.tree_at(lambda q: q.ranges, p, r)


@dataclasses.dataclass(frozen=True)
class PhalangeReach(PhalangeEnv):
    """Reach and hold a random target orientation inside the reachable cone (5-30 deg
    from upright, any azimuth); 4 s episodes, the target shown from t = 0."""

    name = "PhalangeReach"
    defaults = dict(horizon=4.0)

    def default_ranges(self) -> tasks.ReachRanges:
        f = lambda *x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
        return tasks.ReachRanges(
            tilt=f(math.radians(5), math.radians(30)), azimuth=f(0.0, 2 * math.pi), rise=f(0.5, 0.5)
        )

    def sample_task(self, key, ranges):
        return tasks.sample_reach(key, ranges)


PHALANGE_ENVS = {"PhalangeTrack": PhalangeTrack, "PhalangeReach": PhalangeReach}
