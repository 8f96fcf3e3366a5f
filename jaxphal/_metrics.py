"""Scalar metrics of a `Trajectory` (pure JAX: usable in losses, sweeps and summaries).

All are means or extremes over the save grid t = 0, save_dt, ..., t_end.
"""

from __future__ import annotations

import jax.numpy as jnp

from ._config import ConfigError
from ._solve import Trajectory

MM = 1e3  # m -> mm


def tracking_mse_mm2(traj: Trajectory):
    """mean over t and segments of |r_C,real - r_C,virtual|^2 [mm^2]."""
    d = (traj.real_com - traj.virtual_com) * MM
    return jnp.mean(jnp.sum(d**2, axis=-1))


def tracking_rms_mm(traj: Trajectory):
    """Root of `tracking_mse_mm2` [mm]."""
    return jnp.sqrt(tracking_mse_mm2(traj))


def tracking_max_mm(traj: Trajectory):
    """max over t and segments of |r_C,real - r_C,virtual| [mm]."""
    return jnp.max(jnp.linalg.norm(traj.real_com - traj.virtual_com, axis=-1)) * MM


def _angle_error_deg(traj: Trajectory):
    """Real joint displacements theta_k against the joint paths theta_d,k [deg]; tip
    paths have no joint paths."""
    if traj.desired_tip is not None:
        raise ConfigError(
            "angle_mse_deg2, angle_rms_deg, angle_max_deg: need joint paths (trajectory.kind "
            "joints or periodic); tip paths have none: use tip_mse_mm2"
        )
    return jnp.degrees(traj.real_angle - traj.desired_angle)


def angle_mse_deg2(traj: Trajectory):
    """mean over t, joints and axes of (theta_k,real - theta_d,k)^2 [deg^2]: the real
    joints against the joint paths (not the commanded ones)."""
    return jnp.mean(_angle_error_deg(traj) ** 2)


def angle_rms_deg(traj: Trajectory):
    """Root of `angle_mse_deg2` [deg] (joint paths)."""
    return jnp.sqrt(angle_mse_deg2(traj))


def angle_max_deg(traj: Trajectory):
    """max over t, joints and axes of |theta_k,real - theta_d,k| [deg] (joint paths)."""
    return jnp.max(jnp.abs(_angle_error_deg(traj)))


def _tip_error_mm(traj: Trajectory):
    """r_tip,real - r_tip,desired [mm]; joint paths have no desired tip."""
    if traj.desired_tip is None:
        raise ConfigError(
            "tip_mse_mm2, tip_max_mm: need a tip path (trajectory.kind flexion, adduction or "
            "circumduction); joint paths have none: use tracking_mse_mm2"
        )
    return (traj.real_tip - traj.desired_tip) * MM


def tip_mse_mm2(traj: Trajectory):
    """mean_t |r_tip,real - r_tip,desired|^2 [mm^2]: the real tip against the desired path
    (not the commanded one)."""
    return jnp.mean(jnp.sum(_tip_error_mm(traj) ** 2, axis=-1))


def tip_rms_mm(traj: Trajectory):
    return jnp.sqrt(tip_mse_mm2(traj))


def tip_max_mm(traj: Trajectory):
    """max_t |r_tip,real - r_tip,desired| [mm]."""
    return jnp.max(jnp.linalg.norm(_tip_error_mm(traj), axis=-1))


def effort(traj: Trajectory):
    """mean_t sum_i F_CF,i^2 [N^2]."""
    return jnp.mean(jnp.sum(traj.f_cf**2, axis=-1))


def active_effort(traj: Trajectory):
    """mean_t sum_i (F_CF,i - F_PT)^2 [N^2]: controller effort beyond the pre-tension.

    Unlike `effort`, this grows with the gains, so it is what keeps "infinite gain" from
    being the answer of a tuning run.
    """
    return jnp.mean(jnp.sum((traj.f_cf - _pretension(traj)) ** 2, axis=-1))


def _pretension(traj: Trajectory):
    # F_CF = F_PT exactly at t = 0 (the system starts at rest with zero error).
    return traj.f_cf[0]


def peak_force(traj: Trajectory):
    """max_t F_SE per MTU [N]."""
    return jnp.max(traj.f_se, axis=0)


def peak_tendon_force(traj: Trajectory):
    """max over t and MTUs of F_SE [N]."""
    return jnp.max(traj.f_se)


def slack_penalty(traj: Trajectory):
    """mean_{t>0} sum_i max(0, 1 - F_SE,i / (F_PT / 2))^2 [-]: > 0 once a tendon drops
    below half the pre-tension (0 at the reference configurations)."""
    threshold = _pretension(traj) / 2
    return jnp.mean(jnp.sum(jnp.maximum(0.0, 1.0 - traj.f_se[1:] / threshold) ** 2, axis=-1))


def min_force(traj: Trajectory):
    """min over t > 0 of F_SE per MTU [N] (0 = slack; at t = 0 every tendon is unstretched)."""
    return jnp.min(traj.f_se[1:], axis=0)


def energy_residual(traj: Trajectory):
    """max_t |residual| / max_t |work in|: relative closure of the energy balance."""
    e = traj.energy
    work = sum(jnp.sum(v.reshape(v.shape[0], -1), axis=1) for v in e.input.values())
    return jnp.max(jnp.abs(e.residual)) / jnp.maximum(jnp.max(jnp.abs(work)), 1e-300)


LOSSES = {
    "tracking_mse_mm2": tracking_mse_mm2,
    "tip_mse_mm2": tip_mse_mm2,
    "angle_mse_deg2": angle_mse_deg2,
    "effort": effort,
    "active_effort": active_effort,
    "peak_force": peak_tendon_force,
    "slack_penalty": slack_penalty,
}
