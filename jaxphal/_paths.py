"""Desired tip motion of the virtual phalange (paper Sec. 3, eqs. 24-28; MODEL.md Sec. 4)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._params import Path, Phalange

KINDS = ("flexion", "adduction", "circumduction")


def _smoothstep7(tau):
    """7th-order rest-to-rest profile s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7
    (eq. 24 in closed form) and ds/dtau = 140 tau^3 (1 - tau)^3, with tau clipped to [0, 1]."""
    tau = jnp.clip(tau, 0.0, 1.0)
    s = tau**4 * (35 - 84 * tau + 70 * tau**2 - 20 * tau**3)
    ds = 140 * tau**3 * (1 - tau) ** 3
    return s, ds


def desired_angle(t, path: Path):
    """Desired angle [rad] and its rate [rad/s]: theta_d (eqs. 24-26) or theta_c (eq. 28)."""
    if path.kind == "circumduction":
        rate = 2 * jnp.pi * path.rpm / 60
        on = t > path.t_start
        return rate * jnp.maximum(t - path.t_start, 0.0), jnp.where(on, rate, 0.0)
    s1, ds1 = _smoothstep7((t - path.t_start) / path.rise)
    s2, ds2 = _smoothstep7((t - path.t_start - path.rise - path.dwell) / path.fall)
    angle = path.amplitude * (s1 - s2)
    rate = path.amplitude * (ds1 / path.rise - ds2 / path.fall)
    return angle, rate


def desired_tip(
    t, path: Path, phalange: Phalange
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """Desired tip position [m] and velocity v_d(t) [m/s] in {0}.

    Flexion: counter-clockwise about Z0 (tip toward -X0); adduction: clockwise about X0
    (tip toward -Z0); circumduction: eq. 27, a circle of radius r_c in the plane y = l
    starting at the upright tip and moving toward -Z0.
    """
    l = phalange.length
    theta, rate = desired_angle(t, path)
    c, s, zero = jnp.cos(theta), jnp.sin(theta), jnp.zeros_like(theta)
    if path.kind == "flexion":
        pos = l * jnp.stack([-s, c, zero])
        vel = l * rate * jnp.stack([-c, -s, zero])
    elif path.kind == "adduction":
        pos = l * jnp.stack([zero, c, -s])
        vel = l * rate * jnp.stack([zero, -s, -c])
    elif path.kind == "circumduction":
        rc = path.radius
        pos = jnp.stack([rc * (c - 1), l + zero, -rc * s])
        vel = rc * rate * jnp.stack([-s, zero, -c])
    else:
        raise ValueError(f"trajectory.kind: unknown kind {path.kind!r}; expected one of {KINDS}")
    return pos, vel


def breakpoints(path: Path) -> Float[Array, " k"]:
    """Times [s] where the drive has a kink or a jump, for the step-size controller."""
    if path.kind == "circumduction":
        return jnp.stack([path.t_start])
    t1 = path.t_start + path.rise
    t2 = t1 + path.dwell
    return jnp.stack([path.t_start, t1, t2, t2 + path.fall])
