"""Model parameters (one PyTree, traced float leaves) and static solve options.

Every physical number is a float64 array leaf, so a parameter set can be swept with
`jax.vmap` and differentiated with no recompilation. Discrete choices (trajectory kind,
solver, save grid, number of MTUs via array shapes) are static.
Units are SI (m, kg, s, N, rad); the reference values are in `configs/` and docs/model.md.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

Scalar = Float[Array, ""]
Vec3 = Float[Array, "3"]


class Phalange(eqx.Module):
    """The segments of the chain (docs/model.md Secs. 1, 11): uniform cylinders, each
    with its body frame at its base centre O11 and its long axis = body y (Table 1).

    One segment (the paper's phalange) holds scalars; a chain of N holds (N,) arrays.
    `parent[k]` is -1 (the ground) or an earlier segment; the joint at segment k's base
    attaches it to its parent's tip O12, or to the ground point `base`.
    """

    length: Float[Array, "*n"]  # l [m]
    radius: Float[Array, "*n"]  # r [m]
    mass: Float[Array, "*n"]  # m [kg]
    base: Vec3 | float = 0.0  # ground anchor of ground-parented segments [m], {0}
    parent: tuple[int, ...] = eqx.field(static=True, default=(-1,))
    names: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def n(self) -> int:
        """Number of segments N."""
        return len(self.parent)

    def _per_segment(self, x):
        return jnp.broadcast_to(x, (self.n,))

    @property
    def com(self) -> Float[Array, "n 3"]:
        """Centre of mass C of each segment in its body coordinates [m]."""
        l = self._per_segment(self.length)
        return jnp.stack([0.0 * l, l / 2, 0.0 * l], axis=-1)

    @property
    def tip(self) -> Float[Array, "n 3"]:
        """Tip O12 of each segment in its body coordinates [m]."""
        l = self._per_segment(self.length)
        return jnp.stack([0.0 * l, l, 0.0 * l], axis=-1)

    @property
    def inertia(self) -> Float[Array, "n 3"]:
        """Principal inertia about C in body axes [kg m^2]: m(3r^2+l^2)/12, m r^2/2."""
        m, r, l = (self._per_segment(x) for x in (self.mass, self.radius, self.length))
        ixx = m * (3 * r**2 + l**2) / 12
        return jnp.stack([ixx, m * r**2 / 2, ixx], axis=-1)

    @property
    def masses(self) -> Float[Array, " n"]:
        return self._per_segment(self.mass)

    def rest_bases(self) -> Float[Array, "n 3"]:
        """Base points O11 in {0} [m] in the rest posture: the chain straight along +Y0,
        every body frame aligned with {0}."""
        l = self._per_segment(self.length)
        bases = []
        for k, p in enumerate(self.parent):
            up = jnp.stack([0.0 * l[k], l[p], 0.0 * l[k]]) if p >= 0 else None
            bases.append(self.base if p < 0 else bases[p] + up)
        return jnp.stack(bases)

    @property
    def reach(self) -> Scalar:
        """Distance from `base` to the last segment's tip at rest [m] (the tip drive's
        arm: l for one segment)."""
        if self.n == 1:
            return jnp.reshape(self.length, ())
        tip = self.rest_bases()[-1] + self.tip[-1]
        return jnp.linalg.norm(tip - self.base)


class Joint(eqx.Module):
    """Compliant joint couplings at each segment's base O11 (eqs. 10-15, Table 2;
    docs/model.md Sec. 11), per axis (x, y, z): (3,) for one segment, (N, 3) for a chain."""

    kt: Float[Array, "*n 3"]  # translational stiffness [N/m], inertial axes
    rt: Float[Array, "*n 3"]  # translational damping [N s/m], inertial axes
    kr: Float[Array, "*n 3"]  # rotational stiffness [N m/rad], child body axes
    rr: Float[Array, "*n 3"]  # rotational damping [N m s/rad], child body axes


class Drive(eqx.Module):
    """Spring-dampers through which flow sources drive the virtual chain: at the last
    segment's tip (tip paths, eqs. 24-28) or at every joint (joint paths, Sec. 11)."""

    kd: Scalar  # tip K_d [N/m]
    rd: Scalar  # tip R_d [N s/m]
    kr: Float[Array, "*n 3"]  # joint drive K_dr [N m/rad], child body axes
    rr: Float[Array, "*n 3"]  # joint drive R_dr [N m s/rad], child body axes


class Controller(eqx.Module):
    """Virtual muscle-tendon controllers, eq. 17: F_CF,i = max(0, K_P,i e_i + R_D,i de_i/dt +
    F_PT); a gain is one value for every MTU (a scalar) or one per MTU, (n_mtu,)."""

    kp: Float[Array, "*n_mtu"]  # K_P [N/m]
    rd: Float[Array, "*n_mtu"]  # R_D [N s/m]
    pretension: Scalar  # F_PT [N]


class MTU(eqx.Module):
    """Passive Hill four-element muscle-tendon units (eqs. 1-2, 19-21), n_mtu of them."""

    kse: Scalar  # series-elastic stiffness K_SE [N/m]
    rde: Scalar  # damping element R_DE [N s/m]
    pe_a: Scalar  # PE force scale a [N]: F_PE = a (exp(b q_PE / L0) - 1)
    pe_b: Scalar  # PE exponent b [-]
    rest_length: Scalar  # L0 [m], turns q_PE into strain
    free_mass: Scalar  # point mass at the free end, delta m [kg]
    insertions: Float[Array, "n_mtu 3"]  # P_i, body coordinates of its segment [m]
    origins: Float[Array, "n_mtu 3"]  # H_i, body coordinates of its segment ({0}: ground) [m]
    via: Float[Array, "n_mtu v 3"]  # via points, body coordinates [m]; rows past
    # `via_count[i]` are unused
    origin_segment: tuple[int, ...] = eqx.field(static=True, default=())  # -1: ground
    insertion_segment: tuple[int, ...] = eqx.field(static=True, default=())
    via_segment: tuple[tuple[int, ...], ...] = eqx.field(static=True, default=())
    names: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def via_count(self) -> tuple[int, ...]:
        return tuple(len(s) for s in self.via_segment)


class Path(eqx.Module):
    """Desired tip motion of the virtual phalange (Sec. 3, eqs. 24-28).

    `kind` picks the motion; the fields a kind does not use are ignored.
    Rest-to-rest (flexion, adduction): 0 until `t_start`, rise to `amplitude` over
    `rise`, hold for `dwell`, return to 0 over `fall`. Circumduction: a circle of
    `radius` at `rpm` revolutions per minute from `t_start`. Joint paths (docs/model.md
    Sec. 11): "joints", the rest-to-rest profile to `angles` per joint; "periodic",
    A (sin(2 pi f tau + phase) - sin(phase)) for tau = t - t_start > 0.
    """

    kind: str = eqx.field(static=True)  # see `jaxphal._paths.KINDS`
    amplitude: Scalar  # theta_f [rad]
    t_start: Scalar  # [s]
    rise: Scalar  # [s]
    dwell: Scalar  # [s]
    fall: Scalar  # [s]
    radius: Scalar  # r_c [m]
    rpm: Scalar  # N [rev/min]
    angles: Float[Array, "*n 3"] | float = 0.0  # joint paths: amplitudes A_k [rad],
    # child body axes
    phase: Float[Array, "*n 3"] | float = 0.0  # periodic joint paths: phases [rad]
    frequency: Scalar | float = 1.0  # periodic joint paths [Hz]


class Command(eqx.Module):
    """A time-varying offset added to the commanded path (trajectory optimisation).

    `offsets[k]` is the offset at knot k: of the tip [m], (k, 3), on tip paths; of every
    joint's angles [rad], body axes, (k, N, 3), on joint paths. Knots sit at uniform
    times from the motion's start `t_start` (offset 0) to t_end. Zero knots: no offset.
    """

    offsets: Float[Array, "k *n 3"]
    t_end: Scalar  # [s] time of the last knot (the config's sim.t_end)


class Params(eqx.Module):
    """All model parameters: one PyTree whose leaves are float64 arrays."""

    phalange: Phalange
    joint: Joint
    drive: Drive
    controller: Controller
    mtu: MTU
    path: Path
    gravity: Vec3  # [m/s^2], zero in the paper
    command: Command

    @property
    def n_mtu(self) -> int:
        return self.mtu.insertions.shape[0]

    @property
    def n_segment(self) -> int:
        return self.phalange.n


@dataclasses.dataclass(frozen=True)
class Options:
    """Static choices of a solve: changing any of them recompiles.

    `solver` is a diffrax solver name; `pcoeff`/`icoeff` are the PID step-size
    controller's coefficients; the solution is saved at t = 0, save_dt, ..., t_end.
    """

    t_end: float = 60.0  # [s]
    save_dt: float = 0.1  # [s]
    solver: str = "auto"  # "auto": rodas4, or kvaerno5 when differentiated (`solve`)
    root_finder: str = "newton"  # "newton" | "chord" (implicit solvers' stage solves)
    rtol: float = 1e-6
    atol: float = 1e-9
    max_steps: int = 20_000
    pcoeff: float = 0.3
    icoeff: float = 0.3
    energy: bool = True  # integrate the energy ledger alongside the state

    @property
    def n_save(self) -> int:
        return int(round(self.t_end / self.save_dt)) + 1


class Config(eqx.Module):
    """A complete simulation: traced parameters plus static options."""

    params: Params
    options: Options = eqx.field(static=True)
