"""Desired tip motions of the learning tasks, sampled per episode.

One `Task` PyTree describes an episode's motion; its integer `kind` is traced, so a
batch of environments can run different motions in one compiled step:

- 0 flexion-extension and 1 adduction-abduction: the 7th-order rest-to-rest profile
  of paper eq. 24 (`jaxphal.desired_angle`), rising to `amplitude` about the axis that tilts the
  tip toward `direction` (-X0 for flexion, -Z0 for adduction, as in the paper), holding
  for `dwell`, returning over `fall`;
- 2 circumduction: the circle of paper eqs. 27-28 (radius `radius`, `rpm`) from
  `t_start`, projected radially onto the sphere |tip| = l that the tip can reach
  (the paper's circle lies in the plane y = l, up to 2 r_c off that sphere);
- 3 reach: a target orientation, `amplitude` away from upright toward `direction`.
  The target is the desired tip from t = 0; `plan` is the rest-to-rest move to it
  over `rise` that the PD CNS baseline drives its virtual phalange along.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from jaxphal import Path, Phalange, desired_angle, desired_tip

FLEXION, ADDUCTION, CIRCUMDUCTION, REACH = 0, 1, 2, 3
# The rest-to-rest motions' timing ranges [s], uniform in [lo, hi] (phalange and finger).
TIMING = dict(t_start=(0.3, 1.0), rise=(0.8, 1.5), dwell=(0.5, 1.5), fall=(0.8, 1.5))
KIND_NAMES = ("flexion", "adduction", "circumduction", "reach")
_FLEXION_DIR = (-1.0, 0.0, 0.0)
_ADDUCTION_DIR = (0.0, 0.0, -1.0)


class Task(eqx.Module):
    """One episode's desired motion (SI units); fields unused by `kind` are ignored."""

    kind: Int[Array, ""]  # FLEXION | ADDUCTION | CIRCUMDUCTION | REACH
    direction: Float[Array, 3]  # horizontal unit vector the tip tilts toward
    amplitude: Float[Array, ""]  # tilt from upright [rad]
    t_start: Float[Array, ""]  # [s]
    rise: Float[Array, ""]  # [s]
    dwell: Float[Array, ""]  # [s]
    fall: Float[Array, ""]  # [s]
    radius: Float[Array, ""]  # circumduction circle radius r_c [m]
    rpm: Float[Array, ""]  # circumduction speed N [rev/min]


def _path(task: Task, kind: str) -> Path:
    return Path(
        kind, task.amplitude, task.t_start, task.rise, task.dwell, task.fall, task.radius, task.rpm
    )


def _tilt(angle, rate, direction, length):
    """Tip at `angle` from upright toward `direction`, and its velocity."""
    up = jnp.array([0.0, 1.0, 0.0])
    c, s = jnp.cos(angle), jnp.sin(angle)
    return length * (c * up + s * direction), length * rate * (-s * up + c * direction)


def _circle(task: Task, t, length, projected: bool):
    ph = Phalange(length, 0.0 * length, 0.0 * length)
    pos, vel = desired_tip(t, _path(task, "circumduction"), ph)
    if not projected:
        return pos, vel
    norm = jnp.sqrt(jnp.sum(pos**2))
    unit = pos / norm
    return length * unit, length / norm * (vel - unit * jnp.dot(unit, vel))


def plan(task: Task, t, length, projected: bool = False):
    """The planned tip position [m] and velocity [m/s] at time t [s] (a reach follows
    the rest-to-rest move to its target). With `projected=False` the circumduction
    circle is the paper's (what the PD CNS drives its virtual tip along)."""
    angle, rate = desired_angle(t, _path(task, "flexion"))
    reach_angle, reach_rate = desired_angle(
        t, eqx.tree_at(lambda p: p.dwell, _path(task, "flexion"), jnp.inf)
    )
    rr = _tilt(angle, rate, task.direction, length)
    reach = _tilt(reach_angle, reach_rate, task.direction, length)
    circle = _circle(task, t, length, projected)
    return jax.tree_util.tree_map(
        lambda a, b, c: jnp.where(
            task.kind == CIRCUMDUCTION, b, jnp.where(task.kind == REACH, c, a)
        ),
        rr,
        circle,
        reach,
    )


def desired(task: Task, t, length):
    """The tip position [m] and velocity [m/s] the reward asks for at time t [s]:
    the planned path (projected onto the reachable sphere), or a reach's target."""
    pos, vel = plan(task, t, length, projected=True)
    target = _tilt(task.amplitude, 0.0, task.direction, length)
    is_reach = task.kind == REACH
    return jnp.where(is_reach, target[0], pos), jnp.where(is_reach, 0.0, vel)


class TimingRanges(eqx.Module):
    """Ranges of a rest-to-rest motion's timing (uniform in [lo, hi]; `TIMING`)."""

    t_start: Float[Array, 2]  # [s]
    rise: Float[Array, 2]  # [s]
    dwell: Float[Array, 2]  # [s]
    fall: Float[Array, 2]  # [s]


class TrackRanges(TimingRanges):
    """Per-episode randomisation of `PhalangeTrack` (uniform in [lo, hi]; SI units)."""

    kind_probs: Float[Array, 3]  # P(flexion), P(adduction), P(circumduction)
    amplitude: Float[Array, 2]  # [rad]
    radius: Float[Array, 2]  # [m]
    rpm: Float[Array, 2]  # [rev/min]


class ReachRanges(eqx.Module):
    """Per-episode randomisation of `PhalangeReach` targets (uniform; SI units)."""

    tilt: Float[Array, 2]  # polar angle of the target from upright [rad]
    azimuth: Float[Array, 2]  # [rad] about Y0, 0 = toward +X0
    rise: Float[Array, 2]  # duration of the PD CNS's planned move [s]


def _uniform(key, r):
    return jax.random.uniform(key, (), minval=r[0], maxval=r[1])


def sample_track(key, r: TrackRanges) -> Task:
    k = jax.random.split(key, 8)
    kind = jax.random.choice(k[0], 3, p=r.kind_probs / jnp.sum(r.kind_probs))
    direction = jnp.where(kind == ADDUCTION, jnp.array(_ADDUCTION_DIR), jnp.array(_FLEXION_DIR))
    return Task(
        kind,
        direction,
        _uniform(k[1], r.amplitude),
        _uniform(k[2], r.t_start),
        _uniform(k[3], r.rise),
        _uniform(k[4], r.dwell),
        _uniform(k[5], r.fall),
        _uniform(k[6], r.radius),
        _uniform(k[7], r.rpm),
    )


def sample_reach(key, r: ReachRanges) -> Task:
    k = jax.random.split(key, 3)
    psi = _uniform(k[1], r.azimuth)
    direction = jnp.stack([jnp.cos(psi), 0.0 * psi, jnp.sin(psi)])
    zero = jnp.zeros(())
    return Task(
        jnp.asarray(REACH),
        direction,
        _uniform(k[0], r.tilt),
        zero,
        _uniform(k[2], r.rise),
        zero,
        jnp.ones(()),
        jnp.ones(()) * 0.01,
        jnp.ones(()),
    )
