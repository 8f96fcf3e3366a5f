"""The vector field: two rigid chains (virtual and real), their drives, the MTCs and
the Hill MTUs.

Equations and symbols follow docs/model.md Secs. 2-7 (paper eqs. 3-23) and their
generalisation to chains of segments in Sec. 11; the paper's phalange is the
one-segment chain. One function, `evaluate`, computes the state derivative together
with every derived quantity (forces, positions, energies), so the solver and the outputs
share one implementation. Bodies are stacked along a leading segment axis; the static
chain structure (parents, which body holds each tendon path point) becomes constant
gathers and sums, so nothing loops over time-varying values.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._params import Params
from ._paths import TIP_KINDS, command_offset, desired_angle, desired_tip

# Beyond this exponent the PE law continues linearly (C1), so a wild Newton iterate
# cannot overflow exp(); exp(30) ~ 1e13, i.e. a strain of ~4 at the reference b.
_EXP_CAP = 30.0
_TINY = 1e-30


# 3-vector algebra written out component by component: XLA fuses these into one
# elementwise kernel, while tiny dots and length-3 reductions run as separate, slow
# kernels on CPU (most of all inside the batched Jacobians of vmapped solves).
def dot3(a, b):
    """a . b over the last axis (length 3): one product, then its three components (half
    the traced ops of slicing both factors, which shortens every compile)."""
    ab = a * b
    return ab[..., 0] + ab[..., 1] + ab[..., 2]


def cross3(a, b):
    """a x b over the last axis (length 3)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def matvec(m, v):
    """m @ v for 3x3 matrices m (..., 3, 3) and 3-vectors v (..., 3), broadcast."""
    return jnp.stack([dot3(m[..., i, :], v) for i in range(3)], axis=-1)


def tmatvec(m, v):
    """m^T @ v, as `matvec`."""
    return jnp.stack([dot3(m[..., :, i], v) for i in range(3)], axis=-1)


def safe_norm(v):
    """Euclidean norm over the last axis whose gradient at v = 0 is 0, not NaN."""
    sq = dot3(v, v)
    ok = sq > _TINY
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def capped_exp(x):
    """exp(x) for x <= cap, then its tangent line: finite and C1 everywhere."""
    xc = jnp.minimum(x, _EXP_CAP)
    return jnp.exp(xc) * (1.0 + jnp.maximum(x - _EXP_CAP, 0.0))


def capped_exp_integral(x):
    """Integral of `capped_exp` from 0 to x (for the PE stored energy)."""
    xc = jnp.minimum(x, _EXP_CAP)
    d = jnp.maximum(x - _EXP_CAP, 0.0)
    return jnp.exp(xc) - 1.0 + jnp.exp(xc) * (d + d**2 / 2)


class Body(eqx.Module):
    """Rigid-body states of a chain's N segments (docs/model.md Secs. 2, 11), stacked
    along a leading segment axis: 21 numbers per segment.

    The angular momentum is held in body axes, l_b = R^T h (Euler's equations, see
    `_body_rates`): there a ground joint's rotational damper is the constant diagonal
    -R_r omega_b = -(R_r / I_b) l_b, the stiffest term of the model (R_r / I_yy ~ 1.5e8
    1/s), so a Jacobian taken at the start of a step stays exact for it however far the
    body turns within the step. With h in {0} that term rotates with R, and a fixed-step
    W-method with a Jacobian frozen over a control interval (`jaxphal.plant`) blows up
    at a few rad/s.
    """

    p: Float[Array, "n 3"]  # linear momentum [kg m/s], {0}
    l_b: Float[Array, "n 3"]  # angular momentum about C [kg m^2/s], body axes (h = R l_b)
    rot: Float[Array, "n 3 3"]  # R, body to {0}
    r_c: Float[Array, "n 3"]  # position of C [m], {0}
    theta: Float[Array, "n 3"]  # displacement theta_k of the joint at the base [rad], body axes


class Muscles(eqx.Module):
    """Per-MTU states (docs/model.md Secs. 6-7), each of shape (n_mtu,)."""

    q_se: Float[Array, " n"]  # SE extension [m]
    q_pe: Float[Array, " n"]  # PE (and DE) extension [m]
    p_dm: Float[Array, " n"]  # momentum of the free-end point mass [kg m/s]
    eps: Float[Array, " n"] | None  # MTC error epsilon [m]; None in `jaxphal.plant`


class Ledger(eqx.Module):
    """Running energy integrals [J]: work put in by the sources and heat dissipated."""

    work_drive: Float[Array, ""]  # int of the drives' source power (F_dv . v_d, c . omega_d)
    work_mtc: Float[Array, " n"]  # int F_CF s_dot dt per MTU (controller effort sources)
    joint_t: Float[Array, 2]  # translational dampers (virtual, real), all joints
    joint_r: Float[Array, 2]  # rotational dampers (virtual, real), all joints
    drive: Float[Array, ""]  # drive dampers (R_d, R_dr)
    de: Float[Array, " n"]  # MTU damping elements R_DE


class State(eqx.Module):
    """The model's state, in causal order: the emulated CNS (virtual chain, drive
    springs) evolves on its own, the plant (real chain, MTUs) is driven by it, and the
    ledger integrates what both do. Rodas4 relies on this order (`solve`'s `blocks`)."""

    virtual: Body
    q_d: Float[Array, 3] | None  # tip drive spring displacement [m]; None: joint drives
    q_r: Float[Array, "n 3"] | None  # joint drive springs [rad]; None: tip drive
    real: Body
    mtu: Muscles
    ledger: Ledger | None  # None when energy accounting is off


def tip_driven(params: Params) -> bool:
    """Whether the virtual chain is driven at its tip (else at its joints)."""
    return params.path.kind in TIP_KINDS


def rest_body(params: Params) -> Body:
    """The chain at rest, straight along +Y0, every frame aligned with {0} (Sec. 8)."""
    ph = params.phalange
    zeros = jnp.zeros((ph.n, 3))
    rot = jnp.broadcast_to(jnp.eye(3), (ph.n, 3, 3))
    return Body(zeros, zeros, rot, ph.rest_bases() + ph.com, zeros)


def initial_state(params: Params, energy: bool = True) -> State:
    """Rest, everything zero except R = I and r_C at rest (docs/model.md Sec. 8)."""
    n = params.n_mtu
    tip = tip_driven(params)
    zn = jnp.zeros(n)
    return State(
        virtual=rest_body(params),
        q_d=jnp.zeros(3) if tip else None,
        q_r=None if tip else jnp.zeros((params.n_segment, 3)),
        real=rest_body(params),
        mtu=Muscles(zn, zn, zn, zn),
        ledger=Ledger(jnp.zeros(()), zn, jnp.zeros(2), jnp.zeros(2), jnp.zeros(()), zn)
        if energy
        else None,
    )


class Kinematics(eqx.Module):
    """Velocities of a chain's segments, and the body points every load acts at."""

    omega: Float[Array, "n 3"]  # angular velocity [rad/s], {0}
    v_c: Float[Array, "n 3"]  # velocity of C [m/s]
    omega_b: Float[Array, "n 3"]  # angular velocity in body axes [rad/s]
    arm_base: Float[Array, "n 3"]  # O11 - C [m], {0}
    arm_tip: Float[Array, "n 3"]  # O12 - C [m], {0}


def _kinematics(b: Body, params: Params) -> Kinematics:
    ph = params.phalange
    omega_b = b.l_b / ph.inertia  # I_b is diagonal in body axes
    return Kinematics(
        omega=matvec(b.rot, omega_b),
        v_c=b.p / ph.masses[:, None],
        omega_b=omega_b,
        arm_base=matvec(b.rot, -ph.com),
        arm_tip=matvec(b.rot, ph.tip - ph.com),
    )


def _at(b: Body, k: Kinematics, arm):
    """Position and velocity in {0} of the body points at `arm` from each C [m], [m/s]."""
    return b.r_c + arm, k.v_c + cross3(k.omega, arm)


def _with_ground(x, ground):
    """`x` (n, ...) with the ground's value appended: index -1 is then the ground."""
    return jnp.concatenate([x, jnp.broadcast_to(ground, x.shape[1:])[None]])


def _to_parents(x, parent):
    """Per segment, the sum of x (n, ...) over the joints it is the parent of (the
    ground's share dropped); None when every segment hangs from the ground."""
    if all(p < 0 for p in parent):
        return None
    onehot = np.array([[float(p == s) for p in parent] for s in range(len(parent))])
    return jnp.einsum("sk,k...->s...", onehot, x)


class Loads(eqx.Module):
    """Loads on each segment: forces [N] and moments about C [N m] in {0}, couples in
    body axes [N m]."""

    force: Float[Array, "n 3"]
    moment: Float[Array, "n 3"]
    couple: Float[Array, "n 3"]

    def __add__(self, other):
        return jax.tree.map(jnp.add, self, other)


def _reactions(k: Kinematics, parent, force, torque) -> Loads | None:
    """What joint loads on the children (`force` [N] at their bases, `torque` [N m] in
    {0}) put on their parents: -force at the parent's tip and -torque; None when every
    parent is the ground."""
    par = np.maximum(np.array(parent), 0)
    per_joint = jnp.stack([-force, cross3(k.arm_tip[par], -force) - torque], axis=1)
    summed = _to_parents(per_joint, parent)
    if summed is None:
        return None
    return Loads(summed[:, 0], summed[:, 1], jnp.zeros_like(force))


class Coupling(eqx.Module):
    """The joint couplings of a chain (eqs. 10-15; docs/model.md Sec. 11)."""

    loads: Loads
    omega_rel: Float[Array, "n 3"]  # omega_rel,k = R_k^T (omega_k - omega_p(k)) [rad/s]
    energy: Float[Array, ""]  # [J]
    heat_t: Float[Array, ""]  # translational damper heat rate [W]
    heat_r: Float[Array, ""]  # rotational damper heat rate [W]


def _coupling(b: Body, k: Kinematics, params: Params) -> Coupling:
    """Joint k joins its parent's tip (or the ground anchor) to segment k's base O11,k
    with a translational and a rotational spring-damper: F_k = -K_t (r_O11 - r_A) -
    R_t (v_O11 - v_A) on the child at O11, tau_k = R_k (-K_r theta_k - R_r omega_rel,k),
    and their reactions on the parent."""
    j, ph = params.joint, params.phalange
    par = np.array(ph.parent)
    r_o, v_o = _at(b, k, k.arm_base)
    r_tip, v_tip = _at(b, k, k.arm_tip)
    d_r = r_o - _with_ground(r_tip, ph.base)[par]
    d_v = v_o - _with_ground(v_tip, 0.0)[par]
    omega_rel = k.omega_b - tmatvec(b.rot, _with_ground(k.omega, 0.0)[par])
    f_t = -j.kt * d_r - j.rt * d_v
    couple = -j.kr * b.theta - j.rr * omega_rel
    loads = Loads(f_t, cross3(k.arm_base, f_t), couple)
    reaction = _reactions(k, ph.parent, f_t, matvec(b.rot, couple))
    if reaction is not None:
        loads = loads + reaction
    energy = 0.5 * jnp.sum(j.kt * d_r**2) + 0.5 * jnp.sum(j.kr * b.theta**2)
    heat_t = jnp.sum(j.rt * d_v**2)
    heat_r = jnp.sum(j.rr * omega_rel**2)
    return Coupling(loads, omega_rel, energy, heat_t, heat_r)


def _body_rates(b: Body, k: Kinematics, loads: Loads, theta_dot) -> Body:
    """p' = sum F; Euler's equations l_b' = R^T (sum r x F) + tau_b - omega_b x l_b for
    the moments about C in {0} and the couples tau_b in body axes (the same as
    h' = sum r x F + R tau_b for h = R l_b); R' = [w x] R, r_C' = v_C, theta' = theta_dot."""
    rot_dot = jnp.swapaxes(cross3(k.omega[:, None, :], jnp.swapaxes(b.rot, -1, -2)), -1, -2)
    l_dot = tmatvec(b.rot, loads.moment) + loads.couple - cross3(k.omega_b, b.l_b)
    return Body(loads.force, l_dot, rot_dot, k.v_c, theta_dot)


def _gravity(params: Params) -> Float[Array, "n 3"]:
    return params.phalange.masses[:, None] * params.gravity


class Tendons(eqx.Module):
    """The n MTUs' paths over a chain (docs/model.md Secs. 5, 11): origin, via points,
    insertion; P points per path (shorter paths padded with zero-length legs)."""

    points: Float[Array, "n p 3"]  # path points Q_j in {0} [m]
    velocity: Float[Array, "n p 3"]  # dQ_j/dt [m/s]
    arm: Float[Array, "n p 3"]  # Q_j - r_C of the body holding Q_j [m]
    pull: Float[Array, "n p 3"]  # u_j - u_{j-1}: force on Q_j per unit tension [-]
    length: Float[Array, " n"]  # L = sum_j |Q_{j+1} - Q_j| [m]
    speed: Float[Array, " n"]  # shortening speed s = -dL/dt [m/s]

    @property
    def insertion(self) -> Float[Array, "n 3"]:
        return self.points[:, -1]


def path_layout(mtu) -> tuple[np.ndarray, np.ndarray]:
    """Static layout of the MTU paths: for path point j of MTU i, its row in
    [origin, via..., insertion] (a padded via slot repeats the point before it, a
    zero-length leg) and the segment holding it (-1: ground)."""
    n, v = len(mtu.origin_segment), max(mtu.via_count, default=0)
    src = np.zeros((n, v + 2), dtype=int)
    seg = np.zeros((n, v + 2), dtype=int)
    for i in range(n):
        c = mtu.via_count[i]
        src[i] = [0, *range(1, c + 1), *[c] * (v - c), v + 1]
        row_segment = {0: mtu.origin_segment[i], v + 1: mtu.insertion_segment[i]}
        row_segment.update({r + 1: s for r, s in enumerate(mtu.via_segment[i])})
        seg[i] = [row_segment[r] for r in src[i]]
    return src, seg


def tendons(b: Body, k: Kinematics, params: Params) -> Tendons:
    """Path points, lengths, directions of pull and shortening speeds on a chain."""
    mtu = params.mtu
    src, seg = path_layout(mtu)
    local = jnp.concatenate([mtu.origins[:, None], mtu.via, mtu.insertions[:, None]], axis=1)
    if local.shape[1] > 2:  # padded via slots
        local = jnp.take_along_axis(local, src[..., None], axis=1)
    ph = params.phalange
    rot = _with_ground(b.rot, jnp.eye(3))[seg]
    arm = matvec(rot, local - _with_ground(ph.com, 0.0)[seg])
    points = _with_ground(b.r_c, 0.0)[seg] + arm
    velocity = _with_ground(k.v_c, 0.0)[seg] + cross3(_with_ground(k.omega, 0.0)[seg], arm)
    d = points[:, 1:] - points[:, :-1]
    leg = safe_norm(d)
    u = d / jnp.maximum(leg, _TINY)[..., None]
    edge = jnp.zeros_like(u[:, :1])
    ue = jnp.concatenate([edge, u, edge], axis=1)
    pull = ue[:, 1:] - ue[:, :-1]
    speed = jnp.sum(dot3(pull, velocity), axis=-1)
    return Tendons(points, velocity, arm, pull, jnp.sum(leg, axis=-1), speed)


def _tendon_loads(tendon: Tendons, f_se, params: Params) -> Loads:
    """The SE tensions' loads on the segments holding the path points (the ground's
    share dropped)."""
    _, seg = path_layout(params.mtu)
    f = f_se[:, None, None] * tendon.pull
    m = cross3(tendon.arm, f)
    force, moment = [], []
    for s in range(params.n_segment):
        rows, cols = np.nonzero(seg == s)
        force.append(jnp.sum(f[rows, cols], axis=0))
        moment.append(jnp.sum(m[rows, cols], axis=0))
    force, moment = jnp.stack(force), jnp.stack(moment)
    return Loads(force, moment, jnp.zeros_like(force))


class Virtual(eqx.Module):
    """The virtual chain driven at its tip or joints (docs/model.md Secs. 4, 11)."""

    d_body: Body
    qd_dot: Float[Array, 3] | None  # tip drive spring rate [m/s]
    qr_dot: Float[Array, "n 3"] | None  # joint drive spring rates [rad/s]
    f_dv: Float[Array, 3] | None  # tip drive force on the virtual tip [N]
    c_dr: Float[Array, "n 3"] | None  # joint drive couples [N m], child body axes
    tip: Float[Array, 3]  # virtual tip position [m]
    joint_energy: Float[Array, ""]  # [J]
    heat_t: Float[Array, ""]  # translational damper heat rate [W]
    heat_r: Float[Array, ""]  # rotational damper heat rate [W]


def driven_virtual(vb: Body, vk: Kinematics, q_d, v_cmd, params: Params, q_r=None, w_d=None):
    """Rates of the virtual chain. Tip drive (eqs. 24-28), on the last segment's tip:
    q_d' = v_cmd - v_O12v, F_dv = K_d q_d + R_d q_d'. Joint drives (Sec. 11), with `q_r`
    and the commanded relative angular velocities `w_d` (n, 3) [rad/s]: q_r' = w_d -
    omega_rel, c = K_dr q_r + R_dr q_r' on each child, its reaction on the parent."""
    drv = params.drive
    cp = _coupling(vb, vk, params)
    loads = cp.loads + Loads(_gravity(params), jnp.zeros_like(vb.p), jnp.zeros_like(vb.p))
    tip_v, v_tip_v = _at(vb, vk, vk.arm_tip)
    qd_dot = f_dv = qr_dot = c_dr = None
    if q_d is not None:
        qd_dot = v_cmd - v_tip_v[-1]
        f_dv = drv.kd * q_d + drv.rd * qd_dot
        loads = Loads(
            loads.force.at[-1].add(f_dv),
            loads.moment.at[-1].add(cross3(vk.arm_tip[-1], f_dv)),
            loads.couple,
        )
    else:
        qr_dot = w_d - cp.omega_rel
        c_dr = drv.kr * q_r + drv.rr * qr_dot
        loads = loads + Loads(jnp.zeros_like(c_dr), jnp.zeros_like(c_dr), c_dr)
        reaction = _reactions(
            vk, params.phalange.parent, jnp.zeros_like(c_dr), matvec(vb.rot, c_dr)
        )
        if reaction is not None:
            loads = loads + reaction
    d_body = _body_rates(vb, vk, loads, cp.omega_rel)
    return Virtual(d_body, qd_dot, qr_dot, f_dv, c_dr, tip_v[-1], cp.energy, cp.heat_t, cp.heat_r)


class Actuated(eqx.Module):
    """The real chain pulled by the Hill MTUs (eqs. 19-23): rates and forces."""

    d_body: Body
    dq_se: Float[Array, " n"]  # [m/s]
    dq_pe: Float[Array, " n"]  # [m/s]
    dp_dm: Float[Array, " n"]  # [N]
    f_se: Float[Array, " n"]  # [N]
    f_pe: Float[Array, " n"]  # [N]
    f_de: Float[Array, " n"]  # [N]
    s_dm: Float[Array, " n"]  # free-end speed [m/s]
    strain: Float[Array, " n"]  # b q_PE / L0 [-]
    joint_energy: Float[Array, ""]  # [J]
    heat_t: Float[Array, ""]  # [W]
    heat_r: Float[Array, ""]  # [W]


def actuated_real(
    rb: Body, rk: Kinematics, tendon: Tendons, q_se, q_pe, p_dm, f_cf, params: Params
) -> Actuated:
    """Rates of the MTU states and of the real chain for activation forces `f_cf` [N]
    (passive Hill MTUs with a tension-only SE, exponential PE in parallel with R_DE,
    eqs. 19-21; the SE tensions act on the path points, eqs. 22-23 and Sec. 11)."""
    mtu = params.mtu
    strain = mtu.pe_b * q_pe / mtu.rest_length
    f_se = mtu.kse * jnp.maximum(q_se, 0.0)
    f_pe = mtu.pe_a * (capped_exp(strain) - 1.0)
    f_de = f_se - f_pe
    qpe_dot = f_de / mtu.rde
    s_dm = p_dm / mtu.free_mass
    cp = _coupling(rb, rk, params)
    zero = jnp.zeros_like(rb.p)
    loads = cp.loads + Loads(_gravity(params), zero, zero) + _tendon_loads(tendon, f_se, params)
    d_body = _body_rates(rb, rk, loads, cp.omega_rel)
    return Actuated(
        d_body,
        s_dm - qpe_dot - tendon.speed,
        qpe_dot,
        f_cf - f_se,
        f_se,
        f_pe,
        f_de,
        s_dm,
        strain,
        cp.energy,
        cp.heat_t,
        cp.heat_r,
    )


class Aux(eqx.Module):
    """Derived quantities at one instant (all SI); n = number of MTUs, N = segments."""

    desired_tip: Float[Array, 3] | None  # tip paths only
    command_tip: Float[Array, 3] | None  # desired_tip + command offset
    desired_angle: Float[Array, ...]  # theta_d (tip paths: the path's angle, scalar)
    virtual_tip: Float[Array, 3]  # last segment's tip
    real_tip: Float[Array, 3]
    real_segment_tip: Float[Array, "N 3"]  # every segment's tip O12
    virtual_segment_tip: Float[Array, "N 3"]
    path: Float[Array, "n p 3"]  # real tendon path points
    insertion: Float[Array, "n 3"]  # real insertion points P_i in {0}
    virtual_insertion: Float[Array, "n 3"]
    tendon_length: Float[Array, " n"]  # path lengths L
    virtual_tendon_length: Float[Array, " n"]
    f_dv: Float[Array, 3] | None  # tip drive force on the virtual tip
    f_cf: Float[Array, " n"]
    f_se: Float[Array, " n"]
    f_pe: Float[Array, " n"]
    f_de: Float[Array, " n"]
    eps_dot: Float[Array, " n"]
    stored: dict  # name -> stored energy [J]
    power_in: Float[Array, ""]  # [W]


def evaluate(t, y: State, params: Params) -> tuple[State, Aux]:
    """State derivative dy/dt and the derived quantities at time t [s]."""
    ph, mtu, ctl, drv = params.phalange, params.mtu, params.controller, params.drive
    vb, rb = y.virtual, y.real
    vk, rk = _kinematics(vb, params), _kinematics(rb, params)

    # The virtual chain driven at its tip or joints (docs/model.md Secs. 4, 11), along the
    # commanded path: the desired path plus the optimisable offset.
    theta_d, w_d = desired_angle(t, params.path)
    offset, offset_rate = command_offset(t, params.command, params.path.t_start)
    tip_d = v_cmd = w_cmd = None
    if y.q_d is not None:
        tip_d, v_d = desired_tip(t, params.path, ph)
        v_cmd = v_d + offset_rate
    else:
        w_cmd = w_d + offset_rate
    virt = driven_virtual(vb, vk, y.q_d, v_cmd, params, y.q_r, w_cmd)

    # Tendon paths, real and virtual (docs/model.md Secs. 5, 11).
    real_t, virt_t = tendons(rb, rk, params), tendons(vb, vk, params)

    # Muscle-tendon controllers, eq. 17 (muscles only pull).
    m = y.mtu
    eps_dot = virt_t.speed - real_t.speed
    f_cf = jnp.maximum(ctl.kp * m.eps + ctl.rd * eps_dot + ctl.pretension, 0.0)

    # Hill MTUs and the real chain they pull (eqs. 19-23).
    act = actuated_real(rb, rk, real_t, m.q_se, m.q_pe, m.p_dm, f_cf, params)
    f_se, f_de, strain = act.f_se, act.f_de, act.strain
    d_mtu = Muscles(q_se=act.dq_se, q_pe=act.dq_pe, p_dm=act.dp_dm, eps=eps_dot)

    # Energy bookkeeping: sources in, dissipation out, stored in between.
    if y.q_d is not None:
        p_drive = dot3(virt.f_dv, v_cmd)
        drive_heat = drv.rd * dot3(virt.qd_dot, virt.qd_dot)
        drive_stored = 0.5 * drv.kd * jnp.sum(y.q_d**2)
    else:
        p_drive = jnp.sum(virt.c_dr * w_cmd)
        drive_heat = jnp.sum(drv.rr * virt.qr_dot**2)
        drive_stored = 0.5 * jnp.sum(drv.kr * y.q_r**2)
    p_mtc = f_cf * act.s_dm
    d_ledger = None
    if y.ledger is not None:
        d_ledger = Ledger(
            work_drive=p_drive,
            work_mtc=p_mtc,
            joint_t=jnp.stack([virt.heat_t, act.heat_t]),
            joint_r=jnp.stack([virt.heat_r, act.heat_r]),
            drive=drive_heat,
            de=f_de**2 / mtu.rde,
        )
    stored = {
        "kinetic_virtual": _kinetic(vb, vk, ph),
        "kinetic_real": _kinetic(rb, rk, ph),
        "joint_virtual": virt.joint_energy,
        "joint_real": act.joint_energy,
        "drive_spring": drive_stored,
        "gravity": -jnp.sum(_gravity(params) * (vb.r_c + rb.r_c)),
        "free_mass": jnp.sum(m.p_dm**2) / (2 * mtu.free_mass),
        "se": jnp.sum(0.5 * mtu.kse * jnp.maximum(m.q_se, 0.0) ** 2),
        "pe": jnp.sum(
            mtu.pe_a * (mtu.rest_length / mtu.pe_b * capped_exp_integral(strain) - m.q_pe)
        ),
    }
    dy = State(
        virtual=virt.d_body,
        q_d=virt.qd_dot,
        q_r=virt.qr_dot,
        real=act.d_body,
        mtu=d_mtu,
        ledger=d_ledger,
    )
    real_tips = _at(rb, rk, rk.arm_tip)[0]
    aux = Aux(
        desired_tip=tip_d,
        command_tip=None if tip_d is None else tip_d + offset,
        desired_angle=theta_d,
        virtual_tip=virt.tip,
        real_tip=real_tips[-1],
        real_segment_tip=real_tips,
        virtual_segment_tip=_at(vb, vk, vk.arm_tip)[0],
        path=real_t.points,
        insertion=real_t.insertion,
        virtual_insertion=virt_t.insertion,
        tendon_length=real_t.length,
        virtual_tendon_length=virt_t.length,
        f_dv=virt.f_dv,
        f_cf=f_cf,
        f_se=f_se,
        f_pe=act.f_pe,
        f_de=f_de,
        eps_dot=eps_dot,
        stored=stored,
        power_in=p_drive + jnp.sum(p_mtc),
    )
    return dy, aux


def _kinetic(b: Body, k: Kinematics, ph) -> Float[Array, ""]:
    """sum over segments of p^2 / 2m + omega . h / 2, with omega . h = omega_b . l_b."""
    return 0.5 * jnp.sum(jnp.sum(b.p**2, axis=-1) / ph.masses) + 0.5 * jnp.sum(k.omega_b * b.l_b)


def vector_field(t, y: State, params: Params) -> State:
    """dy/dt, for `diffrax.ODETerm`."""
    return evaluate(t, y, params)[0]


def observe(ts, ys: State, params: Params) -> Aux:
    """`Aux` at every saved time (vmapped over the leading axis)."""
    return jax.vmap(lambda t, y: evaluate(t, y, params)[1])(ts, ys)
