"""The plant an agent drives: the real phalange and its four Hill MTUs, F_CF given.

The equations are jaxphal's own (`jaxphal._dynamics.actuated_real`, MODEL.md Secs. 2-7);
this module only chooses the state layout and the fixed-step integrator that advances
it over one control interval with the activation forces held constant (zero-order hold).

Integrator: ROS2, the two-stage L-stable Rosenbrock-W method of Verwer, Spee, Blom and
Hundsdorfer (SIAM J. Sci. Comput. 20, 1999), gamma = 1 + 1/sqrt(2):

    (I - gamma h J) k1 = f(y_n)
    (I - gamma h J) k2 = f(y_n + h k1) - 2 k1
    y_{n+1} = y_n + h (3 k1 + k2) / 2

It is second order for *any* matrix J (a W-method), so the Jacobian is formed and
factorised once per control interval and reused by every substep: one LU and two
function evaluations per substep. It is linearly implicit (no Newton iterations), so
its cost is fixed, which is what a batched `lax.scan` wants. L-stability damps the
stiff modes (R_DE/K_SE ~ 6 us, joint dampers on the tiny inertias) that an explicit
scheme would need ~1e6 steps per second for. Its error against jaxphal's adaptive
Kvaerno5 is measured in `tests/test_envs.py::test_pd_cns_matches_simulate`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float

from jaxphal._dynamics import (
    Body,
    _kinematics,
    cross3,
    _point,
    actuated_real,
    driven_virtual,
    initial_state,
    tendons,
)
from jaxphal._params import Params

_GAMMA = 1.0 + 0.5**0.5


class Rigid(eqx.Module):
    """A rigid phalange, jaxphal's `Body` with the angular momentum in body axes.

    l_b = R^T h: in body axes the joint's rotational damper is the constant diagonal
    -R_r omega_b, so a Jacobian taken at the start of a control interval stays exact
    for the stiffest term of the model (R_r / I_yy ~ 1.5e8 1/s) however far the
    phalange turns within it; with h in {0} that term rotates with R and a fixed-step
    scheme with a frozen Jacobian blows up at a few rad/s.
    """

    p: Float[Array, "3"]  # linear momentum [kg m/s], {0}
    l_b: Float[Array, "3"]  # angular momentum about C [kg m^2/s], body axes
    rot: Float[Array, "3 3"]  # R, body to {0}
    r_c: Float[Array, "3"]  # position of C [m], {0}
    theta: Float[Array, "3"]  # rotational-coupling displacement [rad], body axes

    @classmethod
    def from_body(cls, b: Body) -> Rigid:
        return cls(b.p, b.rot.T @ b.h, b.rot, b.r_c, b.theta)

    @property
    def body(self) -> Body:
        """The same state in jaxphal's layout (h = R l_b in {0})."""
        return Body(self.p, self.rot @ self.l_b, self.rot, self.r_c, self.theta)

    def rates(self, d: Body, omega_b) -> Rigid:
        """jaxphal's body rates `d` in this layout: l_b' = R^T h' - omega_b x l_b."""
        return Rigid(d.p, self.rot.T @ d.h - cross3(omega_b, self.l_b), d.rot, d.r_c, d.theta)

    def orthonormalised(self) -> Rigid:
        """One Newton-Schulz step towards the nearest rotation: R (3 I - R^T R) / 2."""
        rot = self.rot
        return eqx.tree_at(lambda x: x.rot, self, 0.5 * rot @ (3.0 * jnp.eye(3) - rot.T @ rot))


class Plant(eqx.Module):
    """State of the real phalange and its MTUs (33 numbers for four MTUs)."""

    rigid: Rigid
    q_se: Float[Array, " n"]  # SE extension [m]
    q_pe: Float[Array, " n"]  # PE extension [m]
    p_dm: Float[Array, " n"]  # free-end momentum [kg m/s]


def rest_plant(params: Params) -> Plant:
    """Upright, at rest, every MTU element unstretched (MODEL.md Sec. 8)."""
    y = initial_state(params, energy=False)
    return Plant(Rigid.from_body(y.real), y.mtu.q_se, y.mtu.q_pe, y.mtu.p_dm)


def plant_rates(y: Plant, f_cf, params: Params) -> Plant:
    """dy/dt of the plant for activation forces `f_cf` (n,) [N] (jaxphal's equations)."""
    body = y.rigid.body
    k = _kinematics(body, params)
    act = actuated_real(body, k, tendons(body, k, params), y.q_se, y.q_pe, y.p_dm, f_cf, params)
    return Plant(y.rigid.rates(act.d_body, k.omega_b), act.dq_se, act.dq_pe, act.dp_dm)


class Readout(eqx.Module):
    """What sensors see of the plant (SI units, {0} frame)."""

    rot: Float[Array, "3 3"]  # R, body to {0}
    omega: Float[Array, "3"]  # angular velocity [rad/s]
    tip: Float[Array, "3"]  # tip position O12 [m]
    tip_vel: Float[Array, "3"]  # [m/s]
    base: Float[Array, "3"]  # base point O11 [m]
    insertion: Float[Array, "n 3"]  # P_i [m]
    length: Float[Array, " n"]  # tendon lengths |H_i - P_i| [m]
    length_rate: Float[Array, " n"]  # d length / dt [m/s]
    f_se: Float[Array, " n"]  # MTU force on the phalange [N]


def readout(y: Plant, params: Params) -> Readout:
    body = y.rigid.body
    k = _kinematics(body, params)
    tip, tip_vel, _ = _point(body, k, params, params.phalange.tip)
    base = _point(body, k, params, jnp.zeros(3))[0]
    t = tendons(body, k, params)
    f_se = params.mtu.kse * jnp.maximum(y.q_se, 0.0)
    return Readout(body.rot, k.omega, tip, tip_vel, base, t.insertion, t.length, -t.speed, f_se)


def ros2(rates, y, t0, dt, n_sub: int, kinks=None, flag_iters: int = 2):
    """Advance `y` (a PyTree) from t0 by dt with `n_sub` ROS2 substeps; `rates(t, y)`
    returns dy/dt as the same PyTree. The Jacobian is taken once, at (t0, y).

    `kinks` (a PyTree of bools shaped like `y`, or None) marks components q that enter
    the rates only through max(q, 0) (the tension-only SE springs). Their Jacobian
    columns switch between 0 (slack) and the taut stiffness at q = 0, and a W matrix
    with the wrong one is what makes a fixed-step scheme blow up when a free-end mass
    snaps a slack tendon taut. So the columns are taken taut once per interval (matrix
    C), the rest of W is factorised once, and every stage picks its own slack/taut flags
    m (taut where q + h k_q > 0, iterated `flag_iters` times) and solves
    (A - gamma h C diag(m) E^T) k = r by the Woodbury identity: one 4x4 solve per flag
    pattern. A W-method is second order for any W, so the flags change stability, not
    the order.
    """
    flat, unravel = ravel_pytree(y)
    n = flat.size

    def f(t, x):
        return ravel_pytree(rates(t, unravel(x)))[0]

    h = dt / n_sub
    eye = jnp.eye(n)
    if kinks is None:
        jac = jax.jacfwd(lambda z: f(t0, z))(flat)
        lu = jsl.lu_factor(eye - (_GAMMA * h) * jac)

        def stage(x, r):
            return jsl.lu_solve(lu, r)
    else:
        idx = np.flatnonzero(np.concatenate([np.ravel(a) for a in jax.tree_util.tree_leaves(kinks)]))
        # Jacobian with every kinked component taut (q -> max(q, tiny) leaves the
        # rates unchanged to first order and puts each max() on its sloped side).
        taut = flat.at[idx].set(jnp.maximum(flat[idx], 1e-300))
        jac = jax.jacfwd(lambda z: f(t0, z))(taut)
        c = jac[:, idx]  # (n, k): the taut columns
        lu = jsl.lu_factor(eye - (_GAMMA * h) * jac.at[:, idx].set(0.0))
        z = jsl.lu_solve(lu, c)  # A^-1 C
        g = (_GAMMA * h) * z[idx]  # gamma h E^T A^-1 C, (k, k)
        eye_k = jnp.eye(idx.size)

        def stage(x, r):
            u = jsl.lu_solve(lu, r)
            q, uq = x[idx], u[idx]
            m = q > 0
            for _ in range(flag_iters):
                s = jnp.linalg.solve(eye_k - g * m[None, :], uq)  # k_q for flags m
                m = q + h * s > 0
            s = jnp.linalg.solve(eye_k - g * m[None, :], uq)
            return u + (_GAMMA * h) * (z @ jnp.where(m, s, 0.0))

    def substep(i, x):
        t = t0 + i * h
        k1 = stage(x, f(t, x))
        k2 = stage(x + h * k1, f(t + h, x + h * k1) - 2.0 * k1)
        return x + h * (1.5 * k1 + 0.5 * k2)

    return unravel(jax.lax.fori_loop(0, n_sub, substep, flat))


def advance_plant(y: Plant, f_cf, params: Params, dt, n_sub: int) -> Plant:
    """The plant after `dt` [s] with `f_cf` held constant."""
    kinks = jax.tree_util.tree_map(lambda a: np.zeros(a.shape, bool), y)
    kinks = eqx.tree_at(lambda x: x.q_se, kinks, np.ones(y.q_se.shape, bool))
    y = ros2(lambda t, x: plant_rates(x, f_cf, params), y, 0.0, dt, n_sub, kinks)
    return eqx.tree_at(lambda x: x.rigid, y, y.rigid.orthonormalised())


class VirtualState(eqx.Module):
    """The emulated CNS's virtual phalange and drive spring (MODEL.md Sec. 4)."""

    rigid: Rigid
    q_d: Float[Array, "3"]  # drive spring displacement [m]


def rest_virtual(params: Params) -> VirtualState:
    y = initial_state(params, energy=False)
    return VirtualState(Rigid.from_body(y.virtual), y.q_d)


def virtual_rates(y: VirtualState, v_cmd, params: Params) -> VirtualState:
    body = y.rigid.body
    k = _kinematics(body, params)
    v = driven_virtual(body, k, y.q_d, v_cmd, params)
    return VirtualState(y.rigid.rates(v.d_body, k.omega_b), v.qd_dot)


def advance_virtual(y: VirtualState, v_cmd_fn, t0, params: Params, dt, n_sub: int):
    """The virtual phalange after `dt`, its tip driven with velocity `v_cmd_fn(t)`."""
    y = ros2(lambda t, x: virtual_rates(x, v_cmd_fn(t), params), y, t0, dt, n_sub)
    return eqx.tree_at(lambda x: x.rigid, y, y.rigid.orthonormalised())


def virtual_tendons(y: VirtualState, params: Params):
    """Virtual tendon lengths [m] and their rates [m/s]."""
    body = y.rigid.body
    k = _kinematics(body, params)
    t = tendons(body, k, params)
    return t.length, -t.speed
