"""Invariants: energy balance, orthonormal rotations."""

import numpy as np

import jaxphal as jp
from conftest import config_path, simulated
from jaxphal import _metrics

ENERGY_RTOL = 1e-4  # max |residual| / max |work in|
ORTHO_TOL = 1e-5  # max |R^T R - I|


def test_energy_balance_closes(case):
    tr = simulated(case)
    rel = float(_metrics.energy_residual(tr))
    assert rel < ENERGY_RTOL, f"{case}: energy residual {rel:.3g}"
    # every dissipation account only grows (to the integration tolerance)
    total = sum(h.reshape(len(tr.t), -1).sum(axis=1) for h in tr.energy.dissipated.values())
    for name, heat in tr.energy.dissipated.items():
        assert (np.diff(heat, axis=0) >= -ENERGY_RTOL * total[-1]).all(), name


def test_energy_residual_shrinks_with_tolerance():
    """The residual is integration error, not a modelling error: it converges."""
    loose = float(_metrics.energy_residual(simulated("flexion")))
    tight = jp.simulate(
        jp.load_config(config_path("flexion"), {"solver.rtol": 1e-8, "solver.atol": 1e-11})
    )
    assert float(_metrics.energy_residual(tight)) < loose / 10


def test_rotation_stays_orthonormal(case):
    tr = simulated(case)
    for rot in (tr.real_rot, tr.virtual_rot):
        gram = np.einsum("...ji,...jk->...ik", rot, rot)
        assert np.abs(gram - np.eye(3)).max() < ORTHO_TOL
        assert np.abs(np.linalg.det(rot) - 1).max() < ORTHO_TOL
