"""Scalar metrics of a `Trajectory` (pure JAX: usable in losses, sweeps and summaries).

All are means or extremes over the save grid t = 0, save_dt, ..., t_end.
"""

from __future__ import annotations

import jax.numpy as jnp

from ._solve import Trajectory

MM = 1e3  # m -> mm


def tracking_mse_mm2(traj: Trajectory):
    """mean_t |r_C,real - r_C,virtual|^2 [mm^2]."""
    d = (traj.real_com - traj.virtual_com) * MM
    return jnp.mean(jnp.sum(d**2, axis=-1))


def tracking_rms_mm(traj: Trajectory):
    """Root of `tracking_mse_mm2` [mm]."""
    return jnp.sqrt(tracking_mse_mm2(traj))


def tip_mse_mm2(traj: Trajectory):
    """mean_t |r_tip,real - r_tip,desired|^2 [mm^2]: the real tip against the commanded path."""
    d = (traj.real_tip - traj.desired_tip) * MM
    return jnp.mean(jnp.sum(d**2, axis=-1))


def tip_rms_mm(traj: Trajectory):
    return jnp.sqrt(tip_mse_mm2(traj))


def tip_max_mm(traj: Trajectory):
    """max_t |r_tip,real - r_tip,desired| [mm]."""
    return jnp.max(jnp.linalg.norm(traj.real_tip - traj.desired_tip, axis=-1)) * MM


def effort(traj: Trajectory):
    """mean_t sum_i F_CF,i^2 [N^2]."""
    return jnp.mean(jnp.sum(traj.f_cf**2, axis=-1))


def peak_force(traj: Trajectory):
    """max_t F_SE per MTU [N]."""
    return jnp.max(traj.f_se, axis=0)


def min_force(traj: Trajectory):
    """min over t > 0 of F_SE per MTU [N] (0 = slack; at t = 0 every tendon is unstretched)."""
    return jnp.min(traj.f_se[1:], axis=0)


def energy_residual(traj: Trajectory):
    """max_t |residual| / max_t |work in|: relative closure of the energy balance."""
    e = traj.energy
    work = sum(jnp.sum(v.reshape(v.shape[0], -1), axis=1) for v in e.input.values())
    return jnp.max(jnp.abs(e.residual)) / jnp.maximum(jnp.max(jnp.abs(work)), 1e-300)
