"""`jit`, `vmap` and `grad` compose on simulate; new parameter values never retrace."""

import dataclasses

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxphal as jp
import jaxphal._solve as solve_mod
from conftest import config_path
from jaxphal import _metrics


@pytest.fixture(scope="module")
def short():
    cfg = jp.load_config(
        config_path("flexion"), {"sim.t_end": 15.0, "sim.save_dt": 0.5, "sim.energy": False}
    )
    return cfg


def _with_kp(cfg, kp):
    return jp.Config(jp.set_param(cfg.params, "controller.kp", kp), cfg.options)


# jit(simulate) against the eager entry point, bitwise: test_cache.py (from the cache
# and traced).


# CI time (~60 s, two compiles); in CI the sweep's vmapped solve is checked against
# single solves (test_sweep.py::test_rows_equal_single_solves).
@pytest.mark.slow
def test_vmap_over_gains_matches_individual_runs(short):
    kps = jnp.array([3e3, 6.7e3, 2e4])
    batched = jax.vmap(lambda kp: jp.simulate(_with_kp(short, kp), throw=False).f_se)(kps)
    # Under vmap the Newton loop runs until the slowest member converges, so members
    # take a few extra iterations: agreement is to the solver tolerance, not bitwise.
    tol = 10 * short.options.rtol
    for i, kp in enumerate(kps):
        single = jp.simulate(_with_kp(short, kp)).f_se
        np.testing.assert_allclose(batched[i], single, rtol=tol, atol=tol * 5e-3)


@pytest.mark.slow
def test_grad_composes_and_matches_forward_mode(short):
    """Slow (~2 min): reverse = forward mode is also checked in the default suite by
    test_gradients.py::test_forward_and_reverse_modes_agree."""

    def loss(kp, adjoint):
        traj = jp.solve(
            jp.set_param(short.params, "controller.kp", kp), short.options, adjoint=adjoint
        )
        return _metrics.tip_mse_mm2(traj)

    kp = jnp.asarray(6.7e3)
    g_rev = jax.grad(loss)(kp, dfx.RecursiveCheckpointAdjoint())
    g_fwd = jax.jacfwd(loss)(kp, dfx.ForwardMode())
    assert np.isfinite(g_rev) and g_rev != 0
    np.testing.assert_allclose(g_rev, g_fwd, rtol=1e-8)


def test_new_parameter_values_do_not_retrace(short, monkeypatch):
    calls = []
    real = solve_mod.solve

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(solve_mod, "solve", counting)
    opts = dataclasses.replace(short.options, save_dt=0.25)  # not compiled elsewhere
    for kp, kse in ((5e3, 1.6e5), (8e3, 1.2e5), (1.2e4, 2.0e5)):
        p = jp.set_param(jp.set_param(short.params, "controller.kp", kp), "mtu.kse", kse)
        jp.simulate(jp.Config(p, opts))
    assert len(calls) == 1
