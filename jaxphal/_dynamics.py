"""The vector field: two rigid phalanges, the tip drive, the MTCs and the Hill MTUs.

Equations and symbols follow docs/model.md Secs. 2-7 (paper eqs. 3-23). One function,
`evaluate`, computes the state derivative together with every derived quantity
(forces, positions, energies), so the solver and the outputs share one implementation.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._params import Params
from ._paths import command_offset, desired_tip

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
    """m @ v for a 3x3 matrix m and 3-vectors v (..., 3)."""
    return jnp.stack([dot3(m[i], v) for i in range(3)], axis=-1)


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
    """Rigid-body state (docs/model.md Sec. 2): 21 numbers.

    The angular momentum is held in body axes, l_b = R^T h (Euler's equations, see
    `_body_rates`): there the joint's rotational damper is the constant diagonal
    -R_r omega_b = -(R_r / I_b) l_b, the stiffest term of the model (R_r / I_yy ~ 1.5e8
    1/s), so a Jacobian taken at the start of a step stays exact for it however far the
    body turns within the step. With h in {0} that term rotates with R, and a fixed-step
    W-method with a Jacobian frozen over a control interval (`jaxphal.plant`) blows up
    at a few rad/s.
    """

    p: Float[Array, 3]  # linear momentum [kg m/s], {0}
    l_b: Float[Array, 3]  # angular momentum about C [kg m^2/s], body axes (h = R l_b)
    rot: Float[Array, "3 3"]  # R, body to {0}
    r_c: Float[Array, 3]  # position of C [m], {0}
    theta: Float[Array, 3]  # rotational-coupling displacement theta_b [rad], body axes


class Muscles(eqx.Module):
    """Per-MTU states (docs/model.md Secs. 6-7), each of shape (n_mtu,)."""

    q_se: Float[Array, " n"]  # SE extension [m]
    q_pe: Float[Array, " n"]  # PE (and DE) extension [m]
    p_dm: Float[Array, " n"]  # momentum of the free-end point mass [kg m/s]
    eps: Float[Array, " n"] | None  # MTC error epsilon [m]; None in `jaxphal.plant`


class Ledger(eqx.Module):
    """Running energy integrals [J]: work put in by the sources and heat dissipated."""

    work_drive: Float[Array, ""]  # int F_dv . v_d dt (flow source on the virtual tip)
    work_mtc: Float[Array, " n"]  # int F_CF s_dot dt per MTU (controller effort sources)
    joint_t: Float[Array, 2]  # translational dampers (virtual, real)
    joint_r: Float[Array, 2]  # rotational dampers (virtual, real)
    drive: Float[Array, ""]  # drive damper R_d
    de: Float[Array, " n"]  # MTU damping elements R_DE


class State(eqx.Module):
    """The model's state, in causal order: the emulated CNS (virtual body, drive spring)
    evolves on its own, the plant (real body, MTUs) is driven by it, and the ledger
    integrates what both do. Rodas4 relies on this order (`solve`'s `blocks`)."""

    virtual: Body
    q_d: Float[Array, 3]  # drive spring displacement [m]
    real: Body
    mtu: Muscles
    ledger: Ledger | None  # None when energy accounting is off


def initial_state(params: Params, energy: bool = True) -> State:
    """Rest, upright, everything zero except R = I and r_C = C (docs/model.md Sec. 8)."""
    n = params.n_mtu
    zeros3 = jnp.zeros(3)

    def body():
        return Body(zeros3, zeros3, jnp.eye(3), params.phalange.com, zeros3)

    zn = jnp.zeros(n)
    return State(
        virtual=body(),
        real=body(),
        q_d=zeros3,
        mtu=Muscles(zn, zn, zn, zn),
        ledger=Ledger(jnp.zeros(()), zn, jnp.zeros(2), jnp.zeros(2), jnp.zeros(()), zn)
        if energy
        else None,
    )


class Kinematics(eqx.Module):
    """Velocities and body-point positions of one phalange."""

    omega: Float[Array, 3]  # angular velocity [rad/s], {0}
    v_c: Float[Array, 3]  # velocity of C [m/s]
    omega_b: Float[Array, 3]  # angular velocity in body axes [rad/s]


def _kinematics(b: Body, params: Params) -> Kinematics:
    ph = params.phalange
    omega_b = b.l_b / ph.inertia  # I_b is diagonal in body axes
    return Kinematics(omega=matvec(b.rot, omega_b), v_c=b.p / ph.mass, omega_b=omega_b)


def _point(b: Body, k: Kinematics, params: Params, x_body):
    """Position and velocity in {0} of body points `x_body` (..., 3) [m], [m/s]."""
    arm = matvec(b.rot, x_body - params.phalange.com)
    return b.r_c + arm, k.v_c + cross3(k.omega, arm), arm


def _coupling(b: Body, k: Kinematics, params: Params):
    """Joint coupling at O11 (eqs. 10-15): force [N] and its moment about C [N m] in
    {0}, the rotational couple [N m] in body axes, stored energy [J], heat rates [W]."""
    j = params.joint
    base = jnp.zeros(3)
    r_o, v_o, arm_o = _point(b, k, params, base)
    f_t = -j.kt * r_o - j.rt * v_o
    couple = -j.kr * b.theta - j.rr * k.omega_b
    energy = 0.5 * jnp.sum(j.kt * r_o**2) + 0.5 * jnp.sum(j.kr * b.theta**2)
    heat_t = dot3(j.rt, v_o * v_o)
    heat_r = dot3(j.rr, k.omega_b * k.omega_b)
    return f_t, cross3(arm_o, f_t), couple, energy, heat_t, heat_r


def _body_rates(b: Body, k: Kinematics, force, moment, couple) -> Body:
    """p' = sum F; Euler's equations l_b' = R^T (sum r x F) + tau_b - omega_b x l_b for
    the moments `moment` about C in {0} and the couple `couple` = tau_b in body axes
    (the same as h' = sum r x F + R tau_b for h = R l_b); R' = [w x] R, r_C' = v_C,
    theta_b' = omega_b."""
    rot_dot = cross3(k.omega, b.rot.T).T  # [w x] R, column by column
    l_dot = matvec(b.rot.T, moment) + couple - cross3(k.omega_b, b.l_b)
    return Body(force, l_dot, rot_dot, k.v_c, k.omega_b)


class Aux(eqx.Module):
    """Derived quantities at one instant (all SI); n = number of MTUs."""

    desired_tip: Float[Array, 3]
    command_tip: Float[Array, 3]  # desired_tip + command offset
    virtual_tip: Float[Array, 3]
    real_tip: Float[Array, 3]
    insertion: Float[Array, "n 3"]  # real insertion points P_i in {0}
    virtual_insertion: Float[Array, "n 3"]
    tendon_length: Float[Array, " n"]  # |H_i - P_i|
    virtual_tendon_length: Float[Array, " n"]
    f_dv: Float[Array, 3]  # drive force on the virtual tip
    f_cf: Float[Array, " n"]
    f_se: Float[Array, " n"]
    f_pe: Float[Array, " n"]
    f_de: Float[Array, " n"]
    eps_dot: Float[Array, " n"]
    stored: dict  # name -> stored energy [J]
    power_in: Float[Array, ""]  # [W]


class Tendons(eqx.Module):
    """Lines of pull of the n MTUs on one phalange (docs/model.md Sec. 5)."""

    insertion: Float[Array, "n 3"]  # P_i in {0} [m]
    velocity: Float[Array, "n 3"]  # dP_i/dt [m/s]
    arm: Float[Array, "n 3"]  # P_i - r_C [m]
    length: Float[Array, " n"]  # |H_i - P_i| [m]
    direction: Float[Array, "n 3"]  # u_i = (H_i - P_i) / |H_i - P_i|
    speed: Float[Array, " n"]  # u_i . v_Pi [m/s], the shortening speed (= -d length/dt)


def tendons(b: Body, k: Kinematics, params: Params) -> Tendons:
    """Insertion points, tendon lengths and directions of pull of a phalange."""
    mtu = params.mtu
    r_p, v_p, arm_p = _point(b, k, params, mtu.insertions)
    d = mtu.origins - r_p
    length = safe_norm(d)
    u = d / jnp.maximum(length, _TINY)[:, None]
    return Tendons(r_p, v_p, arm_p, length, u, dot3(u, v_p))


class Virtual(eqx.Module):
    """The virtual phalange driven at its tip (docs/model.md Sec. 4): rates and forces."""

    d_body: Body
    qd_dot: Float[Array, 3]  # drive spring rate [m/s]
    f_dv: Float[Array, 3]  # drive force on the virtual tip [N]
    tip: Float[Array, 3]  # virtual tip position [m]
    joint_energy: Float[Array, ""]  # [J]
    heat_t: Float[Array, ""]  # translational damper heat rate [W]
    heat_r: Float[Array, ""]  # rotational damper heat rate [W]


def driven_virtual(vb: Body, vk: Kinematics, q_d, v_cmd, params: Params) -> Virtual:
    """Rates of the virtual phalange whose tip is driven with velocity `v_cmd` [m/s]
    through the drive spring-damper (eqs. 24-28): q_d' = v_cmd - v_O12v,
    F_dv = K_d q_d + R_d q_d'."""
    ph, drv = params.phalange, params.drive
    tip_v, v_tip_v, arm_tip = _point(vb, vk, params, ph.tip)
    qd_dot = v_cmd - v_tip_v
    f_dv = drv.kd * q_d + drv.rd * qd_dot
    f_t, m_t, couple, e_joint, h_t, h_r = _coupling(vb, vk, params)
    d_body = _body_rates(
        vb, vk, f_t + f_dv + ph.mass * params.gravity, m_t + cross3(arm_tip, f_dv), couple
    )
    return Virtual(d_body, qd_dot, f_dv, tip_v, e_joint, h_t, h_r)


class Actuated(eqx.Module):
    """The real phalange pulled by the Hill MTUs (eqs. 19-23): rates and forces."""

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
    """Rates of the MTU states and of the real phalange for activation forces `f_cf` [N]
    (passive Hill MTUs with a tension-only SE, exponential PE in parallel with R_DE,
    eqs. 19-21; the SE forces act on the real phalange at the insertions, eqs. 22-23)."""
    mtu, ph = params.mtu, params.phalange
    strain = mtu.pe_b * q_pe / mtu.rest_length
    f_se = mtu.kse * jnp.maximum(q_se, 0.0)
    f_pe = mtu.pe_a * (capped_exp(strain) - 1.0)
    f_de = f_se - f_pe
    qpe_dot = f_de / mtu.rde
    s_dm = p_dm / mtu.free_mass
    f_t, m_t, couple, e_joint, h_t, h_r = _coupling(rb, rk, params)
    f_mtu = f_se[:, None] * tendon.direction
    d_body = _body_rates(
        rb,
        rk,
        f_t + jnp.sum(f_mtu, axis=0) + ph.mass * params.gravity,
        m_t + jnp.sum(cross3(tendon.arm, f_mtu), axis=0),
        couple,
    )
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
        e_joint,
        h_t,
        h_r,
    )


def evaluate(t, y: State, params: Params) -> tuple[State, Aux]:
    """State derivative dy/dt and the derived quantities at time t [s]."""
    ph, mtu, ctl, drv = params.phalange, params.mtu, params.controller, params.drive
    vb, rb = y.virtual, y.real
    vk, rk = _kinematics(vb, params), _kinematics(rb, params)
    gravity_force = ph.mass * params.gravity

    # Virtual phalange driven at its tip by the flow source (docs/model.md Sec. 4).
    tip_d, v_d = desired_tip(t, params.path, ph)
    offset, offset_rate = command_offset(t, params.command, params.path.t_start)
    v_cmd = v_d + offset_rate  # the commanded path: desired path + optimisable offset
    virt = driven_virtual(vb, vk, y.q_d, v_cmd, params)

    # Lines of pull, real and virtual (docs/model.md Sec. 5).
    real_t, virt_t = tendons(rb, rk, params), tendons(vb, vk, params)

    # Muscle-tendon controllers, eq. 17 (muscles only pull).
    m = y.mtu
    eps_dot = virt_t.speed - real_t.speed
    f_cf = jnp.maximum(ctl.kp * m.eps + ctl.rd * eps_dot + ctl.pretension, 0.0)

    # Hill MTUs and the real phalange they pull (eqs. 19-23).
    act = actuated_real(rb, rk, real_t, m.q_se, m.q_pe, m.p_dm, f_cf, params)
    f_se, f_de, strain = act.f_se, act.f_de, act.strain
    d_mtu = Muscles(q_se=act.dq_se, q_pe=act.dq_pe, p_dm=act.dp_dm, eps=eps_dot)

    # Energy bookkeeping: sources in, dissipation out, stored in between.
    p_drive = dot3(virt.f_dv, v_cmd)
    p_mtc = f_cf * act.s_dm
    d_ledger = None
    if y.ledger is not None:
        d_ledger = Ledger(
            work_drive=p_drive,
            work_mtc=p_mtc,
            joint_t=jnp.stack([virt.heat_t, act.heat_t]),
            joint_r=jnp.stack([virt.heat_r, act.heat_r]),
            drive=drv.rd * dot3(virt.qd_dot, virt.qd_dot),
            de=f_de**2 / mtu.rde,
        )
    stored = {
        "kinetic_virtual": _kinetic(vb, vk, ph),
        "kinetic_real": _kinetic(rb, rk, ph),
        "joint_virtual": virt.joint_energy,
        "joint_real": act.joint_energy,
        "drive_spring": 0.5 * drv.kd * jnp.sum(y.q_d**2),
        "gravity": -jnp.dot(gravity_force, vb.r_c + rb.r_c),
        "free_mass": jnp.sum(m.p_dm**2) / (2 * mtu.free_mass),
        "se": jnp.sum(0.5 * mtu.kse * jnp.maximum(m.q_se, 0.0) ** 2),
        "pe": jnp.sum(
            mtu.pe_a * (mtu.rest_length / mtu.pe_b * capped_exp_integral(strain) - m.q_pe)
        ),
    }
    dy = State(virtual=virt.d_body, q_d=virt.qd_dot, real=act.d_body, mtu=d_mtu, ledger=d_ledger)
    aux = Aux(
        desired_tip=tip_d,
        command_tip=tip_d + offset,
        virtual_tip=virt.tip,
        real_tip=_point(rb, rk, params, ph.tip)[0],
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
    """p^2 / 2m + omega . h / 2, with omega . h = omega_b . l_b."""
    return 0.5 * jnp.dot(b.p, b.p) / ph.mass + 0.5 * jnp.dot(k.omega_b, b.l_b)


def vector_field(t, y: State, params: Params) -> State:
    """dy/dt, for `diffrax.ODETerm`."""
    return evaluate(t, y, params)[0]


def observe(ts, ys: State, params: Params) -> Aux:
    """`Aux` at every saved time (vmapped over the leading axis)."""
    return jax.vmap(lambda t, y: evaluate(t, y, params)[1])(ts, ys)
