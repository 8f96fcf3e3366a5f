"""Desired motions of the finger tasks, sampled per episode (docs/model.md Sec. 11).

A `FingerTask` gives the joint angles theta_d (N, 3) [rad] (child body axes, as the
joints' own `theta`) the finger should hold or follow; its integer `kind` is traced, so
a batch can mix motions in one compiled step:

- 0 grasp: the rest-to-rest profile (`jaxphal.desired_angle`, kind "joints") to `angles`,
  holding for `dwell`, returning over `fall`;
- 1 tap and 2 MCP circumduction: the periodic joint paths of `configs/finger_tap.toml`
  and `configs/finger_circumduction.toml`, A (sin(2 pi f tau + phase) - sin(phase));
- 3 pose and 4 reach: a posture `angles` to hold from t = 0; reach asks only for the
  fingertip of that posture (any posture that puts the tip there will do). `plan` is the
  rest-to-rest move to it over `rise` that the PD CNS drives its virtual finger along.

`posture_tip` is the forward kinematics of the rigid chain (every joint a rotation by
the rotation vector theta_k), which turns a desired posture into a desired fingertip.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from jaxphal import Path, Phalange, desired_angle

from ._tasks import TimingRanges

GRASP, TAP, CIRCUMDUCTION, POSE, REACH = 0, 1, 2, 3, 4
KIND_NAMES = ("grasp", "tap", "circumduction", "pose", "reach")
TRACK_CONFIGS = ("finger", "finger_tap", "finger_circumduction")  # the shipped motions


class FingerTask(eqx.Module):
    """One episode's desired motion (SI units); fields unused by `kind` are ignored."""

    kind: Int[Array, ""]
    angles: Float[Array, "N 3"]  # grasp, pose, reach: the posture; tap, circle: amplitudes A
    phase: Float[Array, "N 3"]  # periodic paths [rad]
    t_start: Float[Array, ""]  # [s]
    rise: Float[Array, ""]  # [s]
    dwell: Float[Array, ""]  # [s]
    fall: Float[Array, ""]  # [s]
    frequency: Float[Array, ""]  # periodic paths [Hz]


def _path(task: FingerTask, kind: str, dwell=None) -> Path:
    zero = jnp.zeros(())
    return Path(
        kind,
        zero,
        task.t_start,
        task.rise,
        task.dwell if dwell is None else dwell,
        task.fall,
        zero,
        zero,
        task.angles,
        task.phase,
        task.frequency,
    )


def _pick(task: FingerTask, grasp, periodic, hold):
    is_periodic = (task.kind == TAP) | (task.kind == CIRCUMDUCTION)
    is_hold = task.kind >= POSE
    return jax.tree_util.tree_map(
        lambda a, b, c: jnp.where(is_hold, c, jnp.where(is_periodic, b, a)), grasp, periodic, hold
    )


def _moving(task: FingerTask, t):
    """The grasp's and the periodic paths' angles and rates at time t [s]."""
    return desired_angle(t, _path(task, "joints")), desired_angle(t, _path(task, "periodic"))


def plan(task: FingerTask, t) -> tuple[Float[Array, "N 3"], Float[Array, "N 3"]]:
    """The planned joint angles [rad] and rates [rad/s] at time t [s] (a pose or reach
    follows the rest-to-rest move to its posture over `rise`; what the PD CNS drives)."""
    move = desired_angle(t, _path(task, "joints", dwell=jnp.inf))
    return _pick(task, *_moving(task, t), move)


def desired(task: FingerTask, t) -> tuple[Float[Array, "N 3"], Float[Array, "N 3"]]:
    """The joint angles [rad] and rates [rad/s] the reward asks for at time t [s]: the
    planned path, or a pose's posture from t = 0."""
    return _pick(task, *_moving(task, t), (task.angles, jnp.zeros_like(task.angles)))


def _rotation(v):
    """Rotation matrix of the rotation vector v (3,) [rad] (Rodrigues), smooth at v = 0."""
    angle2 = jnp.sum(v**2)
    small = angle2 < 1e-12
    angle = jnp.sqrt(jnp.where(small, 1.0, angle2))
    a = jnp.where(small, 1.0 - angle2 / 6, jnp.sin(angle) / angle)
    b = jnp.where(small, 0.5 - angle2 / 24, (1 - jnp.cos(angle)) / angle**2)
    k = jnp.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return jnp.eye(3) + a * k + b * k @ k


def posture_tip(angles: Float[Array, "N 3"], phalange: Phalange) -> Float[Array, 3]:
    """The last segment's tip [m] in {0} with the joints at `angles` and no joint gaps:
    R_k = R_parent(k) exp([theta_k x]), each base at its parent's tip (or the anchor)."""
    rot, tips = [], []
    for k, p in enumerate(phalange.parent):
        r_p = jnp.eye(3) if p < 0 else rot[p]
        base = phalange.base + jnp.zeros(3) if p < 0 else tips[p]
        rot.append(r_p @ _rotation(angles[k]))
        tips.append(base + rot[k] @ phalange.tip[k])
    return tips[-1]


class FingerRanges(TimingRanges):
    """Per-episode randomisation of the finger tasks (uniform in [lo, hi]; SI units).

    `low`/`high` bound the drawn postures (pose, reach) per joint and body axis; the
    track motions scale the shipped grasp, tap and circle amplitudes by `scale`."""

    kind_probs: Float[Array, 3]  # P(grasp), P(tap), P(circumduction) (FingerTrack)
    low: Float[Array, "N 3"]  # [rad]
    high: Float[Array, "N 3"]  # [rad]
    grasp: Float[Array, "N 3"]  # the grasp's posture at scale 1 [rad]
    tap: Float[Array, "N 3"]  # tap amplitudes A at scale 1 [rad]
    circle: Float[Array, "N 3"]  # circumduction amplitudes A at scale 1 [rad]
    scale: Float[Array, 2]
    tap_frequency: Float[Array, 2]  # [Hz]
    circle_frequency: Float[Array, 2]  # [Hz]


def _uniform(key, r, shape=()):
    return jax.random.uniform(key, shape, minval=r[0], maxval=r[1])


# Phases of the periodic paths: the tap's PIP/DIP and the circle's MCP abduction start
# at their lowest point, so both motions leave the straight finger at rest.
def _tap_phase(n):
    return jnp.zeros((n, 3)).at[1:, 2].set(-jnp.pi / 2)


def _circle_phase(n):
    return jnp.zeros((n, 3)).at[0, 0].set(-jnp.pi / 2)


def sample_track(key, r: FingerRanges) -> FingerTask:
    k = jax.random.split(key, 8)
    kind = jax.random.choice(k[0], 3, p=r.kind_probs / jnp.sum(r.kind_probs))
    scale = _uniform(k[1], r.scale)
    n = r.low.shape[0]
    angles = scale * jnp.where(kind == GRASP, r.grasp, jnp.where(kind == TAP, r.tap, r.circle))
    phase = jnp.where(kind == TAP, _tap_phase(n), jnp.where(kind == GRASP, 0.0, _circle_phase(n)))
    frequency = jnp.where(
        kind == TAP, _uniform(k[6], r.tap_frequency), _uniform(k[7], r.circle_frequency)
    )
    return FingerTask(
        kind,
        angles,
        phase,
        _uniform(k[2], r.t_start),
        _uniform(k[3], r.rise),
        _uniform(k[4], r.dwell),
        _uniform(k[5], r.fall),
        frequency,
    )


def sample_posture(key, r: FingerRanges, kind: int) -> FingerTask:
    """A pose or reach task: a posture uniform in [low, high] per axis, held from t = 0."""
    k = jax.random.split(key, 2)
    angles = jax.random.uniform(k[0], r.low.shape, minval=r.low, maxval=r.high)
    zero, n = jnp.zeros(()), r.low.shape[0]
    return FingerTask(
        jnp.asarray(kind),
        angles,
        jnp.zeros((n, 3)),
        zero,
        _uniform(k[1], r.rise),
        zero,
        jnp.ones(()),
        jnp.ones(()),
    )
