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
    """Uniform cylinder, body frame at the base centre O11, long axis = body y (Table 1)."""

    length: Scalar  # l [m]
    radius: Scalar  # r [m]
    mass: Scalar  # m [kg]

    @property
    def com(self) -> Vec3:
        """Centre of mass C in body coordinates [m]."""
        return jnp.stack([0.0 * self.length, self.length / 2, 0.0 * self.length])

    @property
    def tip(self) -> Vec3:
        """Tip O12 in body coordinates [m]."""
        return jnp.stack([0.0 * self.length, self.length, 0.0 * self.length])

    @property
    def inertia(self) -> Vec3:
        """Principal inertia about C in body axes [kg m^2]: m(3r^2+l^2)/12, m r^2/2."""
        m, r, l = self.mass, self.radius, self.length
        ixx = m * (3 * r**2 + l**2) / 12
        return jnp.stack([ixx, m * r**2 / 2, ixx])


class Joint(eqx.Module):
    """Compliant joint couplings at O11 (eqs. 10-15, Table 2), per axis (x, y, z)."""

    kt: Vec3  # translational stiffness [N/m], inertial axes
    rt: Vec3  # translational damping [N s/m], inertial axes
    kr: Vec3  # rotational stiffness [N m/rad], body axes
    rr: Vec3  # rotational damping [N m s/rad], body axes


class Drive(eqx.Module):
    """Tip spring-damper through which the flow source drives the virtual phalange."""

    kd: Scalar  # K_d [N/m]
    rd: Scalar  # R_d [N s/m]


class Controller(eqx.Module):
    """Virtual muscle-tendon controller, eq. 17: F_CF = max(0, K_P e + R_D de/dt + F_PT)."""

    kp: Scalar  # K_P [N/m]
    rd: Scalar  # R_D [N s/m]
    pretension: Scalar  # F_PT [N]


class MTU(eqx.Module):
    """Passive Hill four-element muscle-tendon units (eqs. 1-2, 19-21), n_mtu of them."""

    kse: Scalar  # series-elastic stiffness K_SE [N/m]
    rde: Scalar  # damping element R_DE [N s/m]
    pe_a: Scalar  # PE force scale a [N]: F_PE = a (exp(b q_PE / L0) - 1)
    pe_b: Scalar  # PE exponent b [-]
    rest_length: Scalar  # L0 [m], turns q_PE into strain
    free_mass: Scalar  # point mass at the free end, delta m [kg]
    insertions: Float[Array, "n_mtu 3"]  # P_i on the phalange, body coordinates [m]
    origins: Float[Array, "n_mtu 3"]  # H_i, fixed in {0} [m]


class Path(eqx.Module):
    """Desired tip motion of the virtual phalange (Sec. 3, eqs. 24-28).

    `kind` picks the motion; the fields a kind does not use are ignored.
    Rest-to-rest (flexion, adduction): 0 until `t_start`, rise to `amplitude` over
    `rise`, hold for `dwell`, return to 0 over `fall`. Circumduction: a circle of
    `radius` at `rpm` revolutions per minute from `t_start`.
    """

    kind: str = eqx.field(static=True)  # "flexion" | "adduction" | "circumduction"
    amplitude: Scalar  # theta_f [rad]
    t_start: Scalar  # [s]
    rise: Scalar  # [s]
    dwell: Scalar  # [s]
    fall: Scalar  # [s]
    radius: Scalar  # r_c [m]
    rpm: Scalar  # N [rev/min]


class Command(eqx.Module):
    """A time-varying offset added to the commanded tip path (trajectory optimisation).

    `offsets[k]` is the offset [m] at knot k; knots sit at uniform times from the
    motion's start `t_start` (offset 0) to t_end. Zero knots: no offset.
    """

    offsets: Float[Array, "k 3"]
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
