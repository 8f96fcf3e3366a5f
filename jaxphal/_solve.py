"""Integrating the model with diffrax and packaging the result as a `Trajectory`."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import time

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from diffrax._solver.runge_kutta import CalculateJacobian  # pinned diffrax range
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float, Int

from ._dynamics import State, initial_state, observe, vector_field
from ._linalg import LU
from ._params import Config, Options, Params
from ._rosenbrock import Rodas4

RESULTS = dfx.RESULTS


SOLVERS = {
    "kvaerno3": dfx.Kvaerno3,
    "kvaerno4": dfx.Kvaerno4,
    "kvaerno5": dfx.Kvaerno5,
    "rodas4": Rodas4,
    "tsit5": dfx.Tsit5,
    "dopri5": dfx.Dopri5,
    "dopri8": dfx.Dopri8,
}


class Energy(eqx.Module):
    """Energy accounts on the save grid [J]; each array has shape (n_save,) or (n_save, n).

    Balance: input = (stored - stored[0]) + dissipated, so `residual` ~ 0.
    """

    stored: dict  # element -> stored energy
    dissipated: dict  # element -> heat dissipated since t = 0
    input: dict  # source -> work done since t = 0
    residual: Float[Array, " t"]  # sum(input) - (sum(stored) - sum(stored)[0]) - sum(dissipated)


class Stats(eqx.Module):
    num_steps: Int[Array, ""]
    num_accepted: Int[Array, ""]
    num_rejected: Int[Array, ""]
    result: RESULTS


class Trajectory(eqx.Module):
    """A simulated run on the save grid; positions in {0} [m], forces [N], n = n_mtu."""

    t: Float[Array, " t"]  # [s]
    # theta_d or theta_c [rad]; joint paths: theta_d,k per joint and body axis (t, N, 3)
    desired_angle: Float[Array, "t ..."]
    desired_tip: Float[Array, "t 3"] | None  # the task's tip path (tip paths only)
    command_tip: Float[Array, "t 3"] | None  # the path the virtual tip is driven along
    real_com: Float[Array, "t N 3"]  # per segment
    virtual_com: Float[Array, "t N 3"]
    real_tip: Float[Array, "t 3"]  # the last segment's tip
    virtual_tip: Float[Array, "t 3"]
    real_segment_tip: Float[Array, "t N 3"]  # every segment's tip O12
    virtual_segment_tip: Float[Array, "t N 3"]
    real_rot: Float[Array, "t N 3 3"]  # R, body to {0}
    virtual_rot: Float[Array, "t N 3 3"]
    real_angle: Float[Array, "t N 3"]  # joint displacements theta_k (body axes) [rad]
    virtual_angle: Float[Array, "t N 3"]
    insertion: Float[Array, "t n 3"]  # real insertion points P_i
    path: Float[Array, "t n p 3"]  # real tendon path points (origin, via..., insertion)
    origins: Float[Array, "n 3"]  # H_i (body coordinates of their segment)
    q_se: Float[Array, "t n"]  # [m]
    q_pe: Float[Array, "t n"]  # [m]
    f_se: Float[Array, "t n"]
    f_pe: Float[Array, "t n"]
    f_de: Float[Array, "t n"]
    f_cf: Float[Array, "t n"]
    eps: Float[Array, "t n"]  # MTC error [m]
    eps_dot: Float[Array, "t n"]  # [m/s]
    tendon_length: Float[Array, "t n"]  # |H_i - P_i| [m]
    virtual_tendon_length: Float[Array, "t n"]
    energy: Energy | None  # None when options.energy is off
    stats: Stats
    state: State  # the raw solver states on the grid


ROOT_FINDERS = ("newton", "chord", "chord-step")


def _finite_root(y, result):
    """The root where the stage solve succeeded, else zeros (a zero stage increment).

    A failed stage solve only makes diffrax reject the step, but optimistix still
    differentiates its root by the implicit function theorem, and lineax raises inside
    a gradient when that tangent solve meets a non-finite iterate. Zeros keep the
    rejected step finite; successful roots pass through unchanged (bit for bit).
    """
    ok = (result == optx.RESULTS.successful) & jnp.all(
        jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(y)])
    )
    return jax.tree.map(lambda x: jnp.where(ok, x, jnp.zeros_like(x)), y)


class _Newton(optx.Newton):
    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        y, aux, stats = super().postprocess(fn, y, aux, args, options, state, tags, result)
        return _finite_root(y, result), aux, stats


class _VeryChord(dfx.VeryChord):
    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        y, aux, stats = super().postprocess(fn, y, aux, args, options, state, tags, result)
        return _finite_root(y, result), aux, stats


@functools.cache
def _jitted_step(cls: type) -> type:
    """`cls` whose `step` is one jitted call, so every trace of the solver loop (forward,
    the checkpointed recomputation, their linearisations) reuses one traced step instead
    of retracing the stages and root finds: same numbers; a reverse-mode gradient's
    trace ~15% shorter."""
    step = eqx.filter_jit(cls.step)
    return type(cls.__name__, (cls,), {"step": lambda self, *args: step(self, *args)})


@functools.cache
def _per_stage(cls: type) -> type:
    """`cls` computing the root finder's Jacobian at every stage (diffrax: once a step)."""
    return type(
        f"{cls.__name__}PerStage", (cls,), {"calculate_jacobian": CalculateJacobian.every_stage}
    )


def _solver(
    options: Options, batching: str = "vmap", blocks: tuple[int, ...] = (), block_field=None
):
    """The diffrax solver; implicit ones get the root finder `options.root_finder`:

    - "newton": full Newton, Jacobian at every iteration. Robust: with the Jacobian
      frozen the stage solves diverge for circumduction, where the tip drive keeps the
      virtual phalange under ~5 N tension (chord then needs ~3x the steps).
    - "chord": Jacobian once per stage, then chord iterations; about half the cost of
      "newton" per step for flexion and adduction, with ~10% more steps.
    - "chord-step": Jacobian once per step (diffrax's scheme) with a looser Newton
      stopping test (kappa 0.5; diffrax's 0.01 rejects most large steps here): ~40% more
      steps than "chord" but a sixth of the LU factorisations, which is what bounds
      vmapped sweeps on CPU. Flexion and adduction only, like "chord".
    """
    try:
        cls = SOLVERS[options.solver]
    except KeyError:
        raise ValueError(
            f"solver.name: unknown solver {options.solver!r}; expected one of {sorted(SOLVERS)}"
        ) from None
    if cls is Rodas4:
        return _jitted_step(Rodas4)(batching=batching, blocks=blocks, block_field=block_field)
    if not issubclass(cls, dfx.AbstractImplicitSolver):
        return _jitted_step(cls)()
    tol = (options.rtol, options.atol, optx.rms_norm)
    linear = {"linear_solver": LU(batching=batching)}
    if options.root_finder == "newton":
        return _jitted_step(cls)(root_finder=_Newton(*tol, **linear))
    chord = _VeryChord(*tol, kappa=0.5, **linear)
    if options.root_finder == "chord":
        return _jitted_step(_per_stage(cls))(root_finder=chord)
    if options.root_finder == "chord-step":
        return _jitted_step(cls)(root_finder=chord)
    raise ValueError(
        f"solver.root_finder: unknown {options.root_finder!r}; expected {ROOT_FINDERS}"
    )


# Wall-clock deadline (time.monotonic()) of the solve now running with a budget (`deadline`).
_DEADLINE = [math.inf]
_CHECK_EVERY = 64  # steps between two looks at the clock (a host callback each)


class _Deadline(dfx.AbstractAdaptiveStepSizeController):
    """Wraps a step-size controller: every `_CHECK_EVERY` attempted steps a host callback
    compares the clock with `_DEADLINE`; past it, the solve stops with
    `RESULTS.event_occurred`, reported as the status 'budget'. The steps themselves are
    the wrapped controller's, so a solve that finishes in time is unchanged."""

    controller: dfx.AbstractAdaptiveStepSizeController

    @property
    def rtol(self):
        return self.controller.rtol

    @property
    def atol(self):
        return self.controller.atol

    @property
    def norm(self):
        return self.controller.norm

    def wrap(self, direction):
        return _Deadline(self.controller.wrap(direction))

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        t1, inner = self.controller.init(terms, t0, t1, y0, dt0, args, func, error_order)
        return t1, (inner, jnp.zeros((), jnp.int32))

    def adapt_step_size(self, t0, t1, y0, y1_candidate, args, y_error, error_order, state):
        inner, count = state
        keep, next_t0, next_t1, jump, inner, result = self.controller.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, inner
        )
        late = jax.lax.cond(
            count % _CHECK_EVERY == _CHECK_EVERY - 1,
            lambda t: jax.pure_callback(
                lambda t: np.full(np.shape(t), time.monotonic() > _DEADLINE[0]),
                jax.ShapeDtypeStruct((), jnp.bool_),
                t,
                vmap_method="expand_dims",
            ),
            lambda t: jnp.zeros((), jnp.bool_),
            t1,
        )
        result = RESULTS.where(late, RESULTS.event_occurred, result)
        return keep, next_t0, next_t1, jump, (inner, count + 1), result


@contextlib.contextmanager
def deadline(budget_s: float):
    """Solves with a budget (`solve(..., budget=True)`) run inside stop `budget_s` wall-clock
    seconds after entering."""
    old = _DEADLINE[0]
    _DEADLINE[0] = time.monotonic() + budget_s
    try:
        yield
    finally:
        _DEADLINE[0] = old


def resolved(options: Options, differentiated: bool) -> Options:
    """`options` with `solver = "auto"` made concrete: Rodas4 for forward solves (2-5x
    faster than Kvaerno5 per solve and 10-100x more accurate at the same tolerances) and
    Kvaerno5 for solves that are differentiated (an `adjoint` given, as `rollout` does):
    differentiating a Rosenbrock step differentiates its Jacobian, which costs 20-25x a
    solve where Kvaerno5's gradients cost 2-5x (docs/performance.md)."""
    if options.solver != "auto":
        return options
    return dataclasses.replace(options, solver="kvaerno5" if differentiated else "rodas4")


def causal_blocks(state0: State):
    """The flat state's causal blocks (see `State`) for Rodas4: their bounds (n_cns,
    n_phys) (the CNS evolves on its own, the plant follows it, the energy ledger after
    them feeds nothing back) and the vector field as a function of the blocks,
    `block_field(t, (cns, plant, ledger), params)`, equal to the flat one."""
    parts = (
        (state0.virtual, state0.q_d, state0.q_r),
        (state0.real, state0.mtu),
        state0.ledger,
    )
    flat_parts, unravel_parts = zip(*(ravel_pytree(part) for part in parts))

    @jax.jit
    def block_field(t, ys, args):
        (virtual, q_d, q_r), (real, mtu), ledger = (u(y) for u, y in zip(unravel_parts, ys))
        y = State(virtual, q_d, q_r, real, mtu, ledger)
        return ravel_pytree(vector_field(t, y, args))[0]

    n_cns = flat_parts[0].size
    return (n_cns, n_cns + flat_parts[1].size), block_field


@eqx.filter_jit
def solve(
    params: Params,
    options: Options,
    *,
    throw: bool = True,
    adjoint: dfx.AbstractAdjoint | None = None,
    progress: bool = False,
    batching: str = "vmap",
    budget: bool = False,
) -> Trajectory:
    """Integrate the model from rest over [0, t_end] and sample it every `save_dt`.

    Pure and jit-/vmap-/grad-compatible, and compiled once per `options` and structure
    of `params` (`eqx.filter_jit`: the field is a fresh closure on every call, so without
    it each call from Python compiled again, ~15 s). With `throw=True` a failed solve
    raises at run time (`eqx.error_if`); with `throw=False` the failure is reported in
    `trajectory.stats.result` and the states after it are non-finite.
    `batching` picks how a vmapped solve runs its linear algebra (`jaxphal._linalg`):
    "vmap" (default, differentiable), "cpu" (vectorised solves, for CPU sweeps) or
    "cpu-memberwise" (several CPU devices at once). With `budget`, the solve stops (status
    'budget', the samples after the stop non-finite) once the clock passes the deadline
    set by `deadline`; a host callback every 64 steps looks at it.
    """
    options = resolved(options, differentiated=adjoint is not None)
    state0 = initial_state(params, options.energy)
    y0, unravel = ravel_pytree(state0)

    # Jitted so every solver stage, Jacobian and adjoint pass reuses one traced (and
    # linearised) field instead of retracing the model: halves the trace of a
    # reverse-mode gradient; XLA inlines it again, so run time is unchanged.
    @jax.jit
    def field(t, y, args):
        return ravel_pytree(vector_field(t, unravel(y), args))[0]

    blocks, block_field = causal_blocks(state0)
    # Concrete (NumPy), so diffrax checks the save grid at trace time: no host callback
    # in the compiled solve, which can then be serialised and cached (`jaxphal.cache`).
    ts = np.linspace(0.0, options.t_end, options.n_save)
    controller = dfx.PIDController(
        rtol=options.rtol,
        atol=options.atol,
        pcoeff=options.pcoeff,
        icoeff=options.icoeff,
        norm=lambda err: optx.rms_norm(err[: blocks[-1]]),  # the ledger does not steer h
    )
    if params.path.kind == "circumduction":  # v_d jumps at t_start (eq. 27)
        controller = dfx.ClipStepSizeController(controller, jump_ts=params.path.t_start[None])
    if budget:
        controller = _Deadline(controller)
    sol = dfx.diffeqsolve(
        dfx.ODETerm(field),
        _solver(options, batching, blocks=blocks, block_field=block_field),
        t0=0.0,
        t1=options.t_end,
        dt0=None,
        y0=y0,
        args=params,
        saveat=dfx.SaveAt(ts=ts),
        stepsize_controller=controller,
        max_steps=options.max_steps,
        adjoint=dfx.RecursiveCheckpointAdjoint() if adjoint is None else adjoint,
        throw=False,
        progress_meter=dfx.TqdmProgressMeter() if progress else dfx.NoProgressMeter(),
    )
    result = sol.result
    finite = jnp.all(jnp.isfinite(sol.ys))
    result = RESULTS.where(finite | (result != RESULTS.successful), result, RESULTS.nonfinite)
    traj = _package(sol.ts, jax.vmap(unravel)(sol.ys), params, sol.stats, result)
    return check(traj) if throw else traj


def _energy(ys: State, stored: dict) -> Energy | None:
    led = ys.ledger
    if led is None:
        return None
    dissipated = {
        "joint_translational": led.joint_t,
        "joint_rotational": led.joint_r,
        "drive_damper": led.drive,
        "mtu_damper": led.de,
    }
    inputs = {"drive": led.work_drive, "controllers": led.work_mtc}

    def total(d):
        return sum(jnp.sum(v.reshape(v.shape[0], -1), axis=1) for v in d.values())

    s = total(stored)
    residual = total(inputs) - (s - s[0]) - total(dissipated)
    return Energy(stored, dissipated, inputs, residual)


def _package(ts, ys: State, params: Params, stats, result) -> Trajectory:
    aux = observe(ts, ys, params)
    return Trajectory(
        t=ts,
        desired_angle=aux.desired_angle,
        desired_tip=aux.desired_tip,
        command_tip=aux.command_tip,
        real_com=ys.real.r_c,
        virtual_com=ys.virtual.r_c,
        real_tip=aux.real_tip,
        virtual_tip=aux.virtual_tip,
        real_segment_tip=aux.real_segment_tip,
        virtual_segment_tip=aux.virtual_segment_tip,
        real_rot=ys.real.rot,
        virtual_rot=ys.virtual.rot,
        real_angle=ys.real.theta,
        virtual_angle=ys.virtual.theta,
        insertion=aux.insertion,
        path=aux.path,
        origins=params.mtu.origins,
        q_se=ys.mtu.q_se,
        q_pe=ys.mtu.q_pe,
        f_se=aux.f_se,
        f_pe=aux.f_pe,
        f_de=aux.f_de,
        f_cf=aux.f_cf,
        eps=ys.mtu.eps,
        eps_dot=aux.eps_dot,
        tendon_length=aux.tendon_length,
        virtual_tendon_length=aux.virtual_tendon_length,
        energy=_energy(ys, aux.stored),
        stats=Stats(
            num_steps=stats["num_steps"],
            num_accepted=stats["num_accepted_steps"],
            num_rejected=stats["num_rejected_steps"],
            result=result,
        ),
        state=ys,
    )


class SimulationError(RuntimeError):
    """A solve that did not reach t_end; the message says why, in one line."""


def status_name(code) -> str:
    """Short name of a `RESULTS` code: 'ok', 'max_steps_reached', ..."""
    for name, item in RESULTS._name_to_item.items():  # equinox Enumeration's name table
        if int(item._value) == int(code):
            if item == RESULTS.event_occurred:  # the solves' one event: `_Deadline`
                return "budget"
            return "ok" if item == RESULTS.successful else name
    return "failed"


def status(result) -> str:
    """Short name of a concrete `RESULTS` item."""
    return status_name(result._value)


def check(traj: Trajectory) -> Trajectory:
    """Raise if the solve failed: `SimulationError` when concrete, else `eqx.error_if`."""
    result = traj.stats.result
    if isinstance(result._value, jax.core.Tracer):
        return result.error_if(traj, result != RESULTS.successful)
    if result != RESULTS.successful:
        finite = np.isfinite(np.asarray(traj.real_tip)).all(axis=1)
        t_ok = float(np.asarray(traj.t)[finite][-1]) if finite.any() else 0.0
        why = "its wall-clock budget ran out" if status(result) == "budget" else RESULTS[result]
        raise SimulationError(
            f"solve failed after t = {t_ok:g} s ({int(traj.stats.num_steps)} steps): {why}"
        )
    return traj


def simulate(
    config: Config, *, throw: bool = True, progress: bool = False, budget_s: float | None = None
) -> Trajectory:
    """Simulate a `Config` (see `load_config`) and return its `Trajectory`.

    Jit-compiled; composes with `jax.jit`, `jax.vmap` and `jax.grad` (the parameters
    are traced, the options static). Called with concrete parameters, it runs the
    compiled solve for `config.options` from the cache (`jaxphal.cache`: memory, then
    disk), compiling it on first use. A failed solve raises `SimulationError` (or, under
    a transformation, an `eqx.error_if` runtime error); `throw=False` returns it with
    `stats.result` set instead. `progress=True` shows a tqdm bar (not cached: the bar
    is a host callback). With `budget_s`, the solve stops after that many wall-clock
    seconds (status 'budget'; with `throw=False` the trajectory holds the samples
    reached, non-finite after); compiled apart, kept in memory only.
    """
    params = config.params
    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(params))
    if budget_s is not None:
        if not budget_s > 0:
            raise ValueError(f"budget_s: must be > 0 seconds, got {budget_s}")
        if traced or progress:
            raise ValueError("budget_s: needs concrete parameters and no progress bar")
        run = compiled_solve(config, budget=True)  # compiled first: the budget is for solving
        with deadline(budget_s):
            traj = run(params)
    elif progress or traced:
        traj = _solve_jit(params, config.options, progress)
    else:
        traj = compiled_solve(config)(params)
    return check(traj) if throw else traj


def compiled_solve(config: Config, timings: dict | None = None, budget: bool = False):
    """The compiled `solve(params, config.options, throw=False, budget=budget)` for
    parameters shaped like `config.params`, through the cache (`timings`: see
    `jaxphal.cache.compiled`; a budgeted solve has a host callback and stays in memory)."""
    from . import cache

    return cache.compiled(
        "solve_budget" if budget else "solve",
        _solve_for(config.options, budget),
        (config.params,),
        static=config.options,
        timings=timings,
    )


@functools.cache
def _solve_for(options: Options, budget: bool = False):
    return jax.jit(lambda params: solve(params, options, throw=False, budget=budget))


@eqx.filter_jit
def _solve_jit(params, options, progress):
    return solve(params, options, throw=False, progress=progress)
