"""Rodas4 (jaxphal._rosenbrock): order, dense output, stiff behaviour, failure handling,
and the shipped cases against the SciPy reference when integrated with it."""

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import referenced, simulated
from jaxphal._rosenbrock import Rodas4
from test_reference import COM_TOL_MM, EXT_RTOL

# y' = -2 t y^2, y(0) = 1: nonlinear and non-autonomous (exercises the df/dt term);
# exact solution y = 1 / (1 + t^2).
NONLINEAR = dfx.ODETerm(lambda t, y, args: -2.0 * t * y**2)
EXACT = lambda t: 1.0 / (1.0 + t**2)  # noqa: E731


def _fixed_step(n: int, ts):
    return dfx.diffeqsolve(NONLINEAR, Rodas4(), 0.0, 2.0, 2.0 / n, jnp.ones(1),
                           stepsize_controller=dfx.ConstantStepSize(),
                           saveat=dfx.SaveAt(ts=ts), max_steps=None).ys[:, 0]


def test_order_four_and_dense_output_order_three():
    """Halving h divides the end-point error by ~2^4 and the dense-output error (between
    steps) by at least ~2^3."""
    ts = jnp.linspace(0.0, 2.0, 41)[1:]
    grid_err, dense_err = [], []
    for n in (10, 20, 40):
        ys = np.asarray(_fixed_step(n, ts))
        err = np.abs(ys - EXACT(np.asarray(ts)))
        grid_err.append(err[-1])  # t = 2 is a step end
        dense_err.append(err[1::2].max())  # t = 0.1, 0.3, ...: inside steps for n = 10
    grid_rate = np.log2(np.array(grid_err[:-1]) / grid_err[1:])
    dense_rate = np.log2(np.array(dense_err[:-1]) / dense_err[1:])
    assert np.all((grid_rate > 3.6) & (grid_rate < 4.6)), grid_rate
    assert np.all(dense_rate > 2.7), dense_rate


def test_stiff_prothero_robinson_takes_large_steps():
    """y' = lambda (y - sin t) + cos t with lambda = -1e6 (exact y = sin t): L-stable and
    stiffly accurate, so the adaptive solve stays on the smooth solution to the tolerance
    with steps up to ~1e5 times the stiff time scale."""
    term = dfx.ODETerm(lambda t, y, args: -1e6 * (y - jnp.sin(t)) + jnp.cos(t))
    sol = dfx.diffeqsolve(term, Rodas4(), 0.0, 10.0, None, jnp.zeros(1),
                          stepsize_controller=dfx.PIDController(rtol=1e-7, atol=1e-9),
                          saveat=dfx.SaveAt(steps=True))
    t = np.asarray(sol.ts)
    t, y = t[np.isfinite(t)], np.asarray(sol.ys[:, 0])[np.isfinite(t)]
    assert np.abs(y - np.sin(t)).max() < 1e-6
    assert len(t) < 100 and np.diff(t).max() > 0.1


def test_non_finite_stage_rejects_the_step():
    """A stage that evaluates to NaN gives y1 = y0 and an infinite error estimate (the
    controller then shrinks the step), never a NaN state."""
    term = dfx.ODETerm(lambda t, y, args: jnp.where(t > 0.5, jnp.nan, -y))
    y1, err, dense, _, result = Rodas4().step(term, 0.0, 1.0, jnp.ones(2), None, None, False)
    assert np.array_equal(np.asarray(y1), np.ones(2)) and np.all(np.isinf(np.asarray(err)))
    assert all(np.all(np.isfinite(np.asarray(v))) for v in dense.values())
    y1, err, *_ = Rodas4().step(term, 0.0, 0.1, jnp.ones(2), None, None, False)
    assert np.all(np.isfinite(np.asarray(y1))) and np.all(np.isfinite(np.asarray(err)))


def test_memberwise_lu_gives_identical_steps():
    term = dfx.ODETerm(lambda t, y, k: -k * y**3 + jnp.sin(t) * y[::-1])
    ks = jnp.linspace(1.0, 50.0, 5)

    def step(solver):
        return jax.vmap(lambda k: solver.step(term, 0.0, 0.3, jnp.array([1.0, 0.5, -0.2]), k,
                                              None, False)[:2])(ks)

    np.testing.assert_array_equal(np.asarray(step(Rodas4())),
                                  np.asarray(step(Rodas4(memberwise_lu=True))))


def test_state_must_be_flat():
    with pytest.raises(ValueError, match="1-D array"):
        Rodas4().init(NONLINEAR, 0.0, 1.0, jnp.ones((2, 2)), None)


@pytest.mark.parametrize("case", ["flexion", "adduction"])
def test_shipped_cases_match_reference_with_rodas4(case):
    """Same tolerances as test_reference.py (the cases ship with Kvaerno5)."""
    ours, ref = simulated(case, **{"solver.name": "rodas4"}), referenced(case)
    for body in ("real", "virtual"):
        err_mm = np.abs(getattr(ours, f"{body}_com") - ref[f"{body}_com"]).max() * 1e3
        assert err_mm < COM_TOL_MM, f"{case} {body} COM differs by {err_mm:.3g} mm"
    for name in ("q_se", "q_pe", "f_se", "f_pe", "eps"):
        rel = (np.abs(getattr(ours, name) - ref[name]).max(axis=0)
               / np.abs(ref[name]).max(axis=0)).max()
        assert rel < EXT_RTOL, f"{case} {name}: relative error {rel:.3g}"


def test_vmapped_sweep_rows_equal_single_solves():
    """A Rodas4 sweep (vmapped solve) gives each member's own solve, to the accuracy of
    two rtol-1e-9 solutions (test_sweep.py's ROW_RTOL)."""
    import jaxphal
    from jaxphal import _metrics
    from jaxphal._config import set_param
    from test_sweep import FAST, ROOT, ROW_RTOL

    config = jaxphal.load_config(ROOT / "configs" / "flexion_fast.toml",
                                 [*FAST, "solver.name=rodas4"])
    kps = np.array([300.0, 3000.0])
    table = jaxphal.sweep(config, {"controller.kp": kps}).table
    assert list(table["status"]) == ["ok", "ok"]
    for i, kp in enumerate(kps):
        traj = jaxphal.solve(set_param(config.params, "controller.kp", kp), config.options)
        np.testing.assert_allclose(table["tracking_mse_mm2"][i],
                                   float(_metrics.tracking_mse_mm2(traj)), rtol=ROW_RTOL)
