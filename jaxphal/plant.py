"""The model's phalanges for a controller of one's own: fixed-step, input held.

The real phalange and its Hill MTUs with the activation forces F_CF given (what an
agent of `jaxphal.envs` sets), and the virtual phalange driven at its tip (what the
paper's PD CNS follows): the equations and state classes (`Body`, `Muscles`) of
`simulate` (docs/model.md Secs. 2-7), advanced over one control interval with the
input held (zero-order hold) by ROS2, a fixed-step Rosenbrock-W method with one
Jacobian per interval or per `n_sub / n_jac` substeps (`jaxphal._rosenbrock.ros2`).
Pure and jit-/vmap-able:

    y = plant.rest(params)
    y = plant.advance(y, f_cf, params, dt=0.01, n_sub=2)
    r = plant.readout(y, params)  # tip, tendon lengths and rates, SE forces, ...
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float

from ._dynamics import (
    Body,
    Muscles,
    _at,
    _kinematics,
    _with_ground,
    actuated_real,
    driven_virtual,
    initial_state,
    tendons,
    tmatvec,
)
from ._params import Params
from ._rosenbrock import jacobian_by_parts, ros2

__all__ = [
    "Body",
    "Muscles",
    "Plant",
    "Readout",
    "VirtualPhalange",
    "advance",
    "advance_virtual",
    "rates",
    "readout",
    "rest",
    "rest_virtual",
    "virtual_rates",
    "virtual_tendons",
]


class Plant(eqx.Module):
    """The real chain and its MTUs (33 numbers for the phalange and four MTUs, 81 for
    the finger and six; `mtu.eps` is None)."""

    real: Body
    mtu: Muscles


def rest(params: Params) -> Plant:
    """Upright, at rest, every MTU element unstretched (docs/model.md Sec. 8)."""
    y = initial_state(params, energy=False)
    return Plant(y.real, Muscles(y.mtu.q_se, y.mtu.q_pe, y.mtu.p_dm, None))


def rates(y: Plant, f_cf, params: Params) -> Plant:
    """dy/dt for the activation forces `f_cf` (n,) [N] (eqs. 19-23)."""
    k = _kinematics(y.real, params)
    m = y.mtu
    a = actuated_real(y.real, k, tendons(y.real, k, params), m.q_se, m.q_pe, m.p_dm, f_cf, params)
    return Plant(a.d_body, Muscles(a.dq_se, a.dq_pe, a.dp_dm, None))


def advance(y: Plant, f_cf, params: Params, dt, n_sub: int, n_jac: int = 1) -> Plant:
    """The plant after `dt` [s] with `f_cf` [N] held: `n_sub` ROS2 substeps, the SE
    extensions treated as the tension-only kinks they are (see `ros2`), the Jacobian
    formed `n_jac` times (once per `n_sub / n_jac` substeps). A chain needs one per
    millisecond or so in fast motion: the joint couplings between moving segments are
    stiff in coordinates that turn with the joints, which a frozen Jacobian misses."""
    if n_sub % n_jac:
        raise ValueError(f"n_jac: must divide n_sub = {n_sub}, got {n_jac}")

    def piece(i, x):
        field = lambda t, z: rates(z, f_cf, params)  # noqa: E731
        return _advance(
            x, field, 0.0, dt / n_jac, n_sub // n_jac, lambda z: z.real, lambda z: z.mtu.q_se
        )

    return piece(0, y) if n_jac == 1 else jax.lax.fori_loop(0, n_jac, piece, y)


class Readout(eqx.Module):
    """What sensors see of the plant (SI units, {0} frame); N segments, n MTUs."""

    rot: Float[Array, "N 3 3"]  # R of each segment, body to {0}
    omega: Float[Array, "N 3"]  # angular velocities [rad/s]
    tip: Float[Array, 3]  # the last segment's tip O12 [m]
    tip_vel: Float[Array, 3]  # [m/s]
    base: Float[Array, "N 3"]  # base points O11 [m]
    segment_tip: Float[Array, "N 3"]  # tips O12 [m]
    gap: Float[Array, "N 3"]  # joint gaps: O11 - the parent's tip (or the anchor) [m]
    theta: Float[Array, "N 3"]  # joint displacements theta_k [rad], child body axes
    omega_rel: Float[Array, "N 3"]  # joint rates R_k^T (w_k - w_parent) [rad/s]
    path: Float[Array, "n p 3"]  # tendon path points, origin to insertion [m]
    insertion: Float[Array, "n 3"]  # P_i [m]
    length: Float[Array, " n"]  # tendon path lengths [m]
    length_rate: Float[Array, " n"]  # d length / dt [m/s]
    f_se: Float[Array, " n"]  # MTU force on the phalange [N]


def readout(y: Plant, params: Params) -> Readout:
    body, ph = y.real, params.phalange
    k = _kinematics(body, params)
    tip, tip_vel = _at(body, k, k.arm_tip)
    base = _at(body, k, k.arm_base)[0]
    par = np.array(ph.parent)
    gap = base - _with_ground(tip, ph.base)[par]
    omega_rel = k.omega_b - tmatvec(body.rot, _with_ground(k.omega, 0.0)[par])
    t = tendons(body, k, params)
    f_se = params.mtu.kse * jnp.maximum(y.mtu.q_se, 0.0)
    return Readout(
        body.rot,
        k.omega,
        tip[-1],
        tip_vel[-1],
        base,
        tip,
        gap,
        body.theta,
        omega_rel,
        t.points,
        t.insertion,
        t.length,
        -t.speed,
        f_se,
    )


class VirtualPhalange(eqx.Module):
    """The emulated CNS's virtual chain and its drive springs (docs/model.md Secs. 4, 11):
    at the tip (`q_d`) for tip paths, at every joint (`q_r`) for joint paths."""

    virtual: Body
    q_d: Float[Array, 3] | None  # tip drive spring displacement [m]
    q_r: Float[Array, "N 3"] | None  # joint drive springs [rad]


def rest_virtual(params: Params) -> VirtualPhalange:
    """At rest, driven as `params.path.kind` says (at the tip or the joints)."""
    y = initial_state(params, energy=False)
    return VirtualPhalange(y.virtual, y.q_d, y.q_r)


def virtual_rates(y: VirtualPhalange, cmd, params: Params) -> VirtualPhalange:
    """dy/dt with the tip driven at the velocity `cmd` (3,) [m/s] (eqs. 24-28), or the
    joints at the relative angular velocities `cmd` (N, 3) [rad/s] (Sec. 11)."""
    k = _kinematics(y.virtual, params)
    if y.q_d is not None:
        v = driven_virtual(y.virtual, k, y.q_d, cmd, params)
    else:
        v = driven_virtual(y.virtual, k, None, None, params, y.q_r, cmd)
    return VirtualPhalange(v.d_body, v.qd_dot, v.qr_dot)


def advance_virtual(
    y: VirtualPhalange, cmd: Callable, t0, params: Params, dt, n_sub: int
) -> VirtualPhalange:
    """The virtual chain after `dt` [s] from time `t0` [s], driven at `cmd(t)` (see
    `virtual_rates`): `n_sub` ROS2 substeps."""
    return _advance(
        y, lambda t, x: virtual_rates(x, cmd(t), params), t0, dt, n_sub, lambda x: x.virtual
    )


def virtual_tendons(y: VirtualPhalange, params: Params):
    """Virtual tendon lengths [m] and their rates [m/s]."""
    k = _kinematics(y.virtual, params)
    t = tendons(y.virtual, k, params)
    return t.length, -t.speed


def _advance(y, field, t0, dt, n_sub, body, kinked=None):
    """`ros2` on the flat state of `y` (a PyTree; `field(t, y)` its rates), its
    Jacobian linearised leaf by leaf (`jacobian_by_leaves`), then one Newton-Schulz step
    of the rotation `body(y).rot` towards the nearest rotation, R (3 I - R^T R) / 2 (a
    fixed-step scheme drifts off R^T R = I)."""
    flat, unravel = ravel_pytree(y)
    kinks = () if kinked is None else _indices(y, kinked)
    # The bodies (first in the flat state) feel the MTUs only through the SE tensions,
    # the kinks: A is block lower triangular. Without its kink columns each MTU's states
    # couple only among themselves: the MTU block is one small system per MTU.
    blocks = () if kinked is None else (np.size(_indices(y, body)),)
    groups = 0 if kinked is None else np.size(kinks)
    assert not blocks or np.array_equal(_indices(y, body), np.arange(blocks[0]))
    assert not groups or (flat.size - blocks[0]) % groups == 0
    jacobian = jacobian_by_leaves(lambda x: ravel_pytree(field(t0, x))[0], y)
    flat_field = lambda t, z: ravel_pytree(field(t, unravel(z)))[0]  # noqa: E731
    y = ros2(
        flat_field, t0, flat, dt, n_sub, kinks, jacobian=jacobian, blocks=blocks, groups=groups
    )
    y = unravel(y)
    rot = body(y).rot
    fixed = 0.5 * rot @ (3.0 * jnp.eye(3) - jnp.swapaxes(rot, -1, -2) @ rot)
    return eqx.tree_at(lambda x: body(x).rot, y, fixed)


def jacobian_by_leaves(f: Callable, like) -> Callable:
    """z -> df/dz for f(tree) (1-D) of a PyTree shaped as `like`, z its flat form
    (`ravel_pytree` order): one linearisation per leaf with the others held fixed
    (`jacobian_by_parts`), so a tangent in, say, an MTU's PE extension runs through
    that MTU's few terms, not the whole field as in one `jax.jacfwd`."""
    leaves, tree = jax.tree_util.tree_flatten(like)
    bounds = np.cumsum([np.size(x) for x in leaves])[:-1].tolist()
    # Jitted, so f is traced once and each leaf's linearisation starts from its jaxpr.
    f_leaves = jax.jit(lambda *z: f(jax.tree_util.tree_unflatten(tree, z)))

    def of_parts(parts):
        return f_leaves(*(p.reshape(np.shape(x)) for p, x in zip(parts, leaves)))

    return lambda z: jacobian_by_parts(of_parts, jnp.split(z, bounds))[1]


def _indices(y, where) -> np.ndarray:
    """Positions of `where(y)` (a leaf or a sub-tree) in `ravel_pytree(y)` (static)."""
    mask = jax.tree_util.tree_map(lambda a: np.zeros(np.shape(a), bool), y)
    mask = eqx.tree_at(where, mask, jax.tree_util.tree_map(np.logical_not, where(mask)))
    return np.flatnonzero(np.concatenate([np.ravel(a) for a in jax.tree_util.tree_leaves(mask)]))
