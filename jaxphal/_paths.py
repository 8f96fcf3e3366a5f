"""Desired motions of the virtual chain: tip paths (paper Sec. 3, eqs. 24-28;
docs/model.md Sec. 4) and joint-angle paths (docs/model.md Sec. 11)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._params import Command, Path, Phalange

TIP_KINDS = ("flexion", "adduction", "circumduction")  # the tip drive follows a tip path
JOINT_KINDS = ("joints", "periodic")  # joint drives follow per-joint angle paths
KINDS = TIP_KINDS + JOINT_KINDS


def _smoothstep7(tau):
    """7th-order rest-to-rest profile s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7
    (eq. 24 in closed form) and ds/dtau = 140 tau^3 (1 - tau)^3, with tau clipped to [0, 1]."""
    tau = jnp.clip(tau, 0.0, 1.0)
    s = tau**4 * (35 - 84 * tau + 70 * tau**2 - 20 * tau**3)
    ds = 140 * tau**3 * (1 - tau) ** 3
    return s, ds


def desired_angle(t, path: Path):
    """Desired angle [rad] and its rate [rad/s]: theta_d (eqs. 24-26) or theta_c (eq. 28);
    for joint paths, theta_d,k per joint and body axis (`path.angles`' shape)."""
    if path.kind == "periodic":
        w = 2 * jnp.pi * path.frequency
        tau = jnp.maximum(t - path.t_start, 0.0)
        on = t > path.t_start
        angle = path.angles * (jnp.sin(w * tau + path.phase) - jnp.sin(path.phase))
        rate = jnp.where(on, path.angles * w * jnp.cos(w * tau + path.phase), 0.0)
        return angle, rate
    if path.kind == "joints":
        path = eqx.tree_at(lambda p: p.amplitude, path, path.angles)
    if path.kind == "circumduction":
        rate = 2 * jnp.pi * path.rpm / 60
        on = t > path.t_start
        return rate * jnp.maximum(t - path.t_start, 0.0), jnp.where(on, rate, 0.0)
    s1, ds1 = _smoothstep7((t - path.t_start) / path.rise)
    s2, ds2 = _smoothstep7((t - path.t_start - path.rise - path.dwell) / path.fall)
    angle = path.amplitude * (s1 - s2)
    rate = path.amplitude * (ds1 / path.rise - ds2 / path.fall)
    return angle, rate


def desired_tip(t, path: Path, phalange: Phalange) -> tuple[Float[Array, 3], Float[Array, 3]]:
    """Desired tip position [m] and velocity v_d(t) [m/s] in {0}.

    Flexion: counter-clockwise about Z0 (tip toward -X0); adduction: clockwise about X0
    (tip toward -Z0); circumduction: eq. 27, a circle of radius r_c in the plane y = l
    starting at the upright tip and moving toward -Z0. For a chain, l is the rest
    distance from the ground anchor to the last segment's tip, and the paths are taken
    about the anchor.
    """
    l, base = phalange.reach, phalange.base
    theta, rate = desired_angle(t, path)
    c, s, zero = jnp.cos(theta), jnp.sin(theta), jnp.zeros_like(theta)
    if path.kind == "flexion":
        pos = base + l * jnp.stack([-s, c, zero])
        vel = l * rate * jnp.stack([-c, -s, zero])
    elif path.kind == "adduction":
        pos = base + l * jnp.stack([zero, c, -s])
        vel = l * rate * jnp.stack([zero, -s, -c])
    elif path.kind == "circumduction":
        rc = path.radius
        pos = base + jnp.stack([rc * (c - 1), l + zero, -rc * s])
        vel = rc * rate * jnp.stack([-s, zero, -c])
    else:
        raise ValueError(f"trajectory.kind: unknown kind {path.kind!r}; expected one of {KINDS}")
    return pos, vel


def offset_shape(kind: str, n_segment: int) -> tuple[int, ...]:
    """Shape of one knot of `Command.offsets`: the tip's (3,) on tip paths, (N, 3), one
    per joint and body axis, on joint paths."""
    return (3,) if kind in TIP_KINDS else (n_segment, 3)


def command_offset(t, command: Command, t_start):
    """Offset of the commanded path at time t and its rate, shaped as one knot: of the
    tip [m], [m/s] (tip paths) or of the joint angles [rad], [rad/s] (joint paths).

    C1 cubic Hermite (Catmull-Rom) through (t_start, 0), (t_1, offsets[0]), ...,
    (t_end, offsets[-1]) at uniform knots; zero before t_start, held after t_end.
    """
    k, shape = command.offsets.shape[0], command.offsets.shape[1:]
    if k == 0:
        return jnp.zeros(shape), jnp.zeros(shape)
    t_end = command.t_end
    values = jnp.concatenate([jnp.zeros((1, *shape)), command.offsets])  # (k + 1, *shape)
    h = (t_end - t_start) / k
    # Catmull-Rom tangents, zero at the start, one-sided at the end.
    ext = jnp.concatenate([values[:1], values, values[-1:]])
    slopes = (ext[2:] - ext[:-2]) / (2 * h)
    slopes = slopes.at[0].set(0.0).at[-1].set((values[-1] - values[-2]) / h)
    x = jnp.clip((t - t_start) / h, 0.0, k - 1e-12)
    i = jnp.floor(x).astype(int)
    u = x - i
    h00, h10, h01, h11 = (
        2 * u**3 - 3 * u**2 + 1,
        u**3 - 2 * u**2 + u,
        -2 * u**3 + 3 * u**2,
        u**3 - u**2,
    )
    d00, d10, d01, d11 = 6 * u**2 - 6 * u, 3 * u**2 - 4 * u + 1, -6 * u**2 + 6 * u, 3 * u**2 - 2 * u
    p0, p1, m0, m1 = values[i], values[i + 1], slopes[i] * h, slopes[i + 1] * h
    pos = h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1
    rate = (d00 * p0 + d10 * m0 + d01 * p1 + d11 * m1) / h
    inside = (t > t_start) & (t < t_end)
    after = t >= t_end
    return jnp.where(after, values[-1], jnp.where(inside, pos, 0.0)), jnp.where(inside, rate, 0.0)
