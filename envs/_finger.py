"""The finger tasks: the phalange envs' plant, reward and termination on a chain.

The physics is a chain config (default `configs/finger.toml`: three segments, six MTUs,
MCP free about flexion and abduction, PIP and DIP about flexion); the agent sets one
activation per MTU. Postures are the joints' own displacements theta_k (child body
axes, `jaxphal.plant.Readout.theta`) on the axes the config leaves free (K_r = 0).

- `FingerPose`: reach and hold a posture drawn per episode; charged the RMS joint-angle
  error over the free axes [deg] (MyoSuite's myoFingerPose*);
- `FingerReach`: bring the fingertip to a target drawn per episode from the reachable
  workspace (the tip of a drawn posture) and hold it; charged the tip error [mm]
  (myoFingerReach*);
- `FingerTrack`: follow the grasp, tap and MCP circumduction of the shipped finger
  configs with randomised amplitude and timing; charged the joint-angle error [deg].
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxphal import Params
from jaxphal import plant as phys

from . import _finger_tasks as ft
from ._env import (
    _OMEGA,
    _POS,
    PREVIEW,
    EnvParams,
    EnvState,
    PhalangeEnv,
    _default_physics,
    _rest_tip,
    _slices,
    hold,
)
from ._tasks import TIMING

_DEG = 180.0 / math.pi


def _physiological_range() -> np.ndarray:
    """`EnvParams.joint_range` of the finger [rad]: the ranges of a human index finger on
    the free axes, MCP abduction +-25 deg and flexion -30 to 90 deg, PIP flexion -10 to
    110 deg, DIP -20 to 90 deg; none on the axes the joints' springs hold. The model
    has no joint limits: under random activations the finger leaves these ranges within
    10-50 ms and then spins through hundreds of degrees at ~1,000 deg/s, where neither
    a real finger goes nor 1 ms substeps converge (docs/rl.md)."""
    lo, hi = np.full((3, 3), -np.inf), np.full((3, 3), np.inf)
    for (segment, axis), (a, b) in {(0, 0): (-25, 25), (0, 2): (-30, 90), (1, 2): (-10, 110),
                                     (2, 2): (-20, 90)}.items():  # fmt: skip
        lo[segment, axis], hi[segment, axis] = math.radians(a), math.radians(b)
    return np.stack([lo, hi])


@dataclasses.dataclass(frozen=True)
class FingerEnv(PhalangeEnv):
    """Base class of the finger tasks (a posture goal; `FingerReach` a tip goal)."""

    config: str = "finger"
    n_sub: int = 10
    n_jac: int = 10  # a Jacobian per millisecond (see `jaxphal.plant.advance`)

    name = "FingerEnv"
    # Posture error [deg]. Divergence at 100 N: a slack tendon's free end coasts and
    # snaps taut again, F ~ v sqrt(K_SE dm); under the PD CNS at 1 ms control such
    # snaps on the finger's near-slack tendons passed 10 N in well-tracked episodes.
    defaults = dict(
        horizon=4.0, error_cap=90.0, max_force=100.0, joint_range=_physiological_range()
    )

    @functools.cached_property
    def free(self) -> np.ndarray:
        """Flat indices into (N, 3) joint axes of the axes free in `config` (K_r = 0)."""
        return np.flatnonzero(np.asarray(_default_physics(self.config).joint.kr) == 0)

    def default_ranges(self, kinds=(1.0, 1.0, 1.0)) -> ft.FingerRanges:
        """Postures within MCP flexion 0-60 deg, abduction +-7.5 deg, PIP 0-70 deg, DIP
        0-45 deg (the grasp's posture; larger MCP abduction drops the near-slack
        interossei, docs/model.md Sec. 11); track motions at 0.5-1 times the shipped
        grasp, tap and circle."""
        f = lambda *x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
        motion = {c: _default_physics(c).path.angles for c in ft.TRACK_CONFIGS}
        grasp = motion["finger"]
        abduction = jnp.zeros_like(grasp).at[0, 0].set(math.radians(7.5))
        return ft.FingerRanges(
            kind_probs=f(*kinds),
            low=-abduction,
            high=grasp + abduction,
            grasp=grasp,
            tap=motion["finger_tap"],
            circle=motion["finger_circumduction"],
            scale=f(0.5, 1.0),
            **{k: f(*v) for k, v in TIMING.items()},
            tap_frequency=f(0.5, 1.5),
            circle_frequency=f(0.25, 0.5),
        )

    def sample_task(self, key, ranges):
        return ft.sample_posture(key, ranges, ft.POSE)

    def start(self, physics: Params, dt: float):
        """The straight finger held by MTCs (`hold`; equal pre-tensions would curl it):
        an equilibrium of its F_CF held, so a fixed point of every step. (It is an
        unstable one: with those activations held the finger leaves it within ~0.1 s.)"""
        return hold(physics)

    def obs_layout(self) -> dict[str, slice]:
        """Where each block of the observation lies. Every block O(1): the phalange
        envs' blocks for every segment (orientations, omega / 2 rad/s, the last tip
        / 10 mm and / 0.05 m/s, tendon lengths, rates and forces), the free joint
        angles [rad] and rates / 2 rad/s, the desired fingertip (- its rest position)
        / 10 mm, the desired free joint angles [rad], rates / 2 rad/s and angles at
        +50, 100, 200 ms (not for a reach), the last action and the phase t / horizon."""
        n, nf = self.num_actions, len(self.free)
        seg = len(_default_physics(self.config).phalange.parent)
        sizes = dict(rot=6 * seg, omega=3 * seg, tip=3, tip_vel=3, length=n, length_rate=n)
        sizes.update(force=n, angle=nf, angle_rate=nf, **self._goal_sizes(nf))
        return _slices(dict(sizes, last_action=n, phase=1))

    def _goal_sizes(self, nf: int) -> dict[str, int]:
        return dict(desired_tip=3, desired=nf, desired_rate=nf, preview=nf * len(PREVIEW))

    def _sensors(self, r: phys.Readout, state: EnvState, params: EnvParams) -> list:
        joints = [r.theta.ravel()[self.free], r.omega_rel.ravel()[self.free] / _OMEGA]
        return super()._sensors(r, state, params) + joints

    def _goal(self, state: EnvState, params: EnvParams) -> list:
        want, rate = ft.desired(state.task, state.t)
        preview = [ft.desired(state.task, state.t + d)[0].ravel()[self.free] for d in PREVIEW]
        tip = (self.desired_tip(state.task, state.t, params) - _rest_tip(params)) / _POS
        return [tip, want.ravel()[self.free], rate.ravel()[self.free] / _OMEGA, *preview]

    def desired_tip(self, task, t, params: EnvParams) -> Float[Array, 3]:
        return ft.posture_tip(ft.desired(task, t)[0], params.physics.phalange)

    def posture_error(self, state: EnvState) -> Float[Array, ""]:
        """RMS over the free joint axes of theta - theta_d [deg]."""
        theta = state.plant.real.theta.ravel()[self.free]
        want = ft.desired(state.task, state.t)[0].ravel()[self.free]
        return jnp.sqrt(jnp.mean((theta - want) ** 2)) * _DEG

    def error(self, state: EnvState, params: EnvParams):
        """The posture error [deg]; info also reports the tip error [mm] (to the
        desired posture's fingertip)."""
        tip_mm = super().error(state, params)[0]
        deg = self.posture_error(state)
        return deg, {"posture_error_deg": deg, "tip_error_mm": tip_mm}


@dataclasses.dataclass(frozen=True)
class FingerPose(FingerEnv):
    """Reach and hold a joint posture drawn per episode (within `default_ranges`); 4 s
    episodes, the posture asked for from t = 0."""

    name = "FingerPose"


@dataclasses.dataclass(frozen=True)
class FingerReach(FingerEnv):
    """Bring the fingertip to a target drawn per episode (the tip of a posture drawn as
    for `FingerPose`) and hold it; 4 s episodes, the target shown from t = 0."""

    name = "FingerReach"
    defaults = dict(FingerEnv.defaults, error_cap=80.0)  # [mm]

    def sample_task(self, key, ranges):
        return ft.sample_posture(key, ranges, ft.REACH)

    def _goal_sizes(self, nf: int) -> dict[str, int]:
        return dict(desired_tip=3)

    def _goal(self, state: EnvState, params: EnvParams) -> list:
        return [(self.desired_tip(state.task, state.t, params) - _rest_tip(params)) / _POS]

    def desired_tip(self, task, t, params: EnvParams) -> Float[Array, 3]:
        return ft.posture_tip(task.angles, params.physics.phalange)

    def error(self, state: EnvState, params: EnvParams):
        """The tip error [mm]."""
        return PhalangeEnv.error(self, state, params)


@dataclasses.dataclass(frozen=True)
class FingerTrack(FingerEnv):
    """Follow the grasp, tap or MCP circumduction (chosen per episode) with randomised
    amplitude and timing; 6 s episodes."""

    name = "FingerTrack"
    defaults = dict(FingerEnv.defaults, horizon=6.0)
    kinds = ft.KIND_NAMES[:3]

    def sample_task(self, key, ranges):
        return ft.sample_track(key, ranges)


FINGER_ENVS = {"FingerPose": FingerPose, "FingerReach": FingerReach, "FingerTrack": FingerTrack}
