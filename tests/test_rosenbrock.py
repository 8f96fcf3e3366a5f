"""Rodas4 (jaxphal._rosenbrock): order, dense output, stiff behaviour, failure handling,
and the shipped cases against the SciPy reference when integrated with it."""

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxphal._rosenbrock import Rodas4

# y' = -2 t y^2, y(0) = 1: nonlinear and non-autonomous (exercises the df/dt term);
# exact solution y = 1 / (1 + t^2).
NONLINEAR = dfx.ODETerm(lambda t, y, args: -2.0 * t * y**2)
EXACT = lambda t: 1.0 / (1.0 + t**2)  # noqa: E731


def _fixed_step(n: int, ts):
    return dfx.diffeqsolve(
        NONLINEAR,
        Rodas4(),
        0.0,
        2.0,
        2.0 / n,
        jnp.ones(1),
        stepsize_controller=dfx.ConstantStepSize(),
        saveat=dfx.SaveAt(ts=ts),
        max_steps=None,
    ).ys[:, 0]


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
    sol = dfx.diffeqsolve(
        term,
        Rodas4(),
        0.0,
        10.0,
        None,
        jnp.zeros(1),
        stepsize_controller=dfx.PIDController(rtol=1e-7, atol=1e-9),
        saveat=dfx.SaveAt(steps=True),
    )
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


def test_sweep_batching_gives_the_same_steps():
    """A vmapped step with the sweeps' linear algebra ("cpu": solves vectorised across the
    batch; "cpu-memberwise": also the LU one member at a time) equals JAX's batching to
    rounding, and the two sweep variants equal each other bit for bit."""
    term = dfx.ODETerm(lambda t, y, k: -k * y**3 + jnp.sin(t) * y[::-1])
    ks = jnp.linspace(1.0, 50.0, 5)

    def step(batching):
        return np.asarray(
            jax.vmap(
                lambda k: jnp.stack(
                    Rodas4(batching=batching).step(
                        term, 0.0, 0.3, jnp.array([1.0, 0.5, -0.2]), k, None, False
                    )[:2]
                )
            )(ks)
        )

    cpu = step("cpu")
    np.testing.assert_allclose(cpu, step("vmap"), rtol=1e-13, atol=1e-15)
    np.testing.assert_array_equal(step("cpu-memberwise"), cpu)


def test_state_must_be_flat():
    with pytest.raises(ValueError, match="1-D array"):
        Rodas4().init(NONLINEAR, 0.0, 1.0, jnp.ones((2, 2)), None)


# A block lower-triangular field: a' depends on a, b' on (a, b), q' (a quadrature) on
# (a, b) only: what `Rodas4(blocks=...)` assumes.
def _triangular(t, y, k):
    a, b = y[:2], y[2:5]
    da = jnp.stack([-k * a[0] ** 3 + a[1], jnp.sin(t) - a[1] * a[0]])
    db = -k * b**3 + jnp.roll(b, 1) * a[0] + jnp.cos(3 * t) * a[1]
    dq = jnp.stack([jnp.sum(a**2) * b[0], jnp.sum(b * a[1])])
    return jnp.concatenate([da, db, dq])


def _triangular_blocks(t, ys, k):
    return _triangular(t, jnp.concatenate(ys), k)


@pytest.mark.parametrize("batching", ["vmap", "cpu", "cpu-memberwise"])
@pytest.mark.parametrize("block_field", [None, _triangular_blocks])
def test_block_triangular_solve_matches_dense(batching, block_field):
    """Factorising W block by block (with a quadrature tail), and linearising the field
    block by block, give the dense step to rounding, vmapped over a batch as in a sweep."""
    term = dfx.ODETerm(_triangular)
    ks = jnp.linspace(1.0, 50.0, 5)
    y0 = jnp.array([1.0, 0.5, -0.2, 0.3, 0.7, 0.0, 0.0])

    @jax.jit  # (eager, op by op, it took ~20 s)
    def step(solver):
        return jax.vmap(lambda k: jnp.stack(solver.step(term, 0.0, 0.3, y0, k, None, False)[:2]))(
            ks
        )

    dense = np.asarray(step(Rodas4()))
    blocked = np.asarray(step(Rodas4(blocks=(2, 5), batching=batching, block_field=block_field)))
    np.testing.assert_allclose(blocked, dense, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("k", [1, 2, 3, 4, 6])
def test_small_lu_matches_lapack(k):
    """The unrolled LU (`small_lu_factor`, elementwise over a batch) against SciPy's
    LAPACK getrf on random matrices, some needing row swaps (a zero or tiny leading
    entry): the same pivots and packed factors; and its solve against NumPy's."""
    import scipy.linalg as sla

    from jaxphal._linalg import small_lu_factor, small_lu_solve

    rng = np.random.default_rng(k)
    a = rng.normal(size=(200, k, k))
    if k > 1:
        a[:50, 0, 0] = 0.0
        a[50:100, 0, 0] *= 1e-9
    b = rng.normal(size=(200, k))
    lu, perm = jax.jit(small_lu_factor)(a)
    for i in range(a.shape[0]):
        lu_ref, piv = sla.lu_factor(a[i])
        rows = np.arange(k)
        for j, p in enumerate(piv):
            rows[[j, p]] = rows[[p, j]]
        np.testing.assert_array_equal(perm[i], rows)
        np.testing.assert_allclose(lu[i], lu_ref, rtol=1e-12, atol=1e-14 * np.abs(lu_ref).max())
    x = jax.jit(small_lu_solve)((lu, perm), b)
    np.testing.assert_allclose(x, np.linalg.solve(a, b[..., None])[..., 0], rtol=1e-9, atol=1e-12)


def test_small_solve_and_its_derivatives_match_dense_solves():
    """`small_solve` (LAPACK for one system, the unrolled LU when vmapped) solves as
    `jnp.linalg.solve` does, and its derivatives in both modes, alone and vmapped, are
    those of `jnp.linalg.solve`."""
    from jaxphal._linalg import small_solve

    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.normal(size=(6, 4, 4)) + 2.0 * np.eye(4))
    b = jnp.asarray(rng.normal(size=(6, 4)))

    def loss(solve):
        return lambda a, b: (
            jnp.sum(jnp.sin(jax.vmap(solve)(a, b))) + jnp.sum(solve(a[0], b[0]) ** 3)
        )

    ours, theirs = loss(small_solve), loss(jnp.linalg.solve)
    np.testing.assert_allclose(
        jax.vmap(small_solve)(a, b), jnp.linalg.solve(a, b[..., None])[..., 0], rtol=1e-12
    )
    for mode in (jax.grad, jax.jacfwd):
        for arg in (0, 1):
            np.testing.assert_allclose(
                jax.jit(mode(ours, arg))(a, b), mode(theirs, arg)(a, b), rtol=1e-10, atol=1e-13
            )


def test_grouped_block_solves_as_dense():
    """`_block_lower` with `groups`: a last block of g interleaved k x k systems (what
    `ros2` declares for the MTUs) below a dense block solves W x = r as a dense solve,
    vmapped over a batch."""
    from jaxphal._rosenbrock import _block_lower

    rng = np.random.default_rng(0)
    n0, k, g, batch = 5, 3, 4, 8
    n = n0 + k * g
    w = np.zeros((batch, n, n))
    w[:, :n0, :n0] = rng.normal(size=(batch, n0, n0)) + 3.0 * np.eye(n0)
    w[:, n0:, :n0] = rng.normal(size=(batch, k * g, n0))
    for i in range(g):  # MTU i: components n0 + i + g * (0, 1, 2)
        at = n0 + i + g * np.arange(k)
        w[:, at[:, None], at[None, :]] = rng.normal(size=(batch, k, k))
    r = rng.normal(size=(batch, n))

    def solve(w, r):
        diagonal = lambda lo, hi: w[lo:hi, lo:hi]  # noqa: E731
        return _block_lower(diagonal, lambda lo, hi: -w[lo:hi, :lo], (n0, n), groups=g)(r)

    x = jax.jit(jax.vmap(solve))(w, r)
    np.testing.assert_allclose(x, np.linalg.solve(w, r[..., None])[..., 0], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("blocks", [(0, 5), (5, 2), (2, 8)])
def test_blocks_must_increase_within_the_state(blocks):
    with pytest.raises(ValueError, match="blocks"):
        Rodas4(blocks=blocks).init(NONLINEAR, 0.0, 1.0, jnp.ones(7), None)


# flexion in the default suite (about a minute); the other cases have the same block
# structure and run in the slow suite.
@pytest.mark.parametrize(
    "case",
    ["flexion", *(pytest.param(c, marks=pytest.mark.slow) for c in ("adduction", "circumduction"))],
)
def test_model_jacobian_is_block_lower_triangular(case):
    """What `solve` tells Rodas4 (`State`'s causal order): the CNS (virtual body, drive
    spring) ignores the plant, and nothing reads the energy ledger. Checked exactly at
    states along a run and off it, with every parameter perturbed (zero ones made
    nonzero), so no structural zero is an accident of the reference values; and Rodas4's
    block-by-block Jacobian of the field of the blocks equals the dense one."""
    from jax.flatten_util import ravel_pytree
    from test_sweep import ROOT

    import jaxphal
    from jaxphal._dynamics import initial_state, vector_field
    from jaxphal._solve import causal_blocks

    config = jaxphal.load_config(ROOT / "configs" / f"{case}.toml", ["sim.t_end=2.0"])
    rng = np.random.default_rng(1)
    params = jax.tree_util.tree_map(
        lambda x: (
            x * rng.uniform(0.5, 2.0, np.shape(x)) + (x == 0) * rng.uniform(0.1, 1.0, np.shape(x))
            if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)
            else x
        ),
        config.params,
    )
    rest = initial_state(params, energy=False)
    n_cns = ravel_pytree((rest.virtual, rest.q_d))[0].size
    n_phys = ravel_pytree(rest)[0].size
    states = jaxphal.simulate(config).state
    state0 = initial_state(params, energy=True)
    _, unravel = ravel_pytree(state0)
    blocks, block_field = causal_blocks(state0)
    assert blocks == (n_cns, n_phys)
    f = lambda t, z: ravel_pytree(vector_field(t, unravel(z), params))[0]
    dense = jax.jit(jax.jacfwd(f, argnums=1))
    by_rodas = jax.jit(lambda t, y: Rodas4(blocks=blocks)._jacobian(f, t, y, params))
    by_blocks = jax.jit(
        lambda t, y: Rodas4(blocks=blocks, block_field=block_field)._jacobian(f, t, y, params)
    )
    for i in (5, 15):
        y = ravel_pytree(jax.tree_util.tree_map(lambda x: x[i], states))[0]
        y = y + 1e-3 * rng.normal(size=y.shape)
        jac = np.asarray(dense(0.1 * i, y))
        assert jac.shape == (n_phys + 14, n_phys + 14)
        assert np.any(jac[:n_cns, :n_cns]) and np.any(jac[n_cns:n_phys, :n_cns])
        assert not np.any(jac[:n_cns, n_cns:]), "the CNS depends on the plant or ledger"
        assert not np.any(jac[:, n_phys:]), "something depends on the energy ledger"
        f0, jac_t = by_rodas(0.1 * i, y)
        f0_b, jac_t_b = by_blocks(0.1 * i, y)
        np.testing.assert_allclose(
            jac_t_b[:, 1:], jac[:, :n_phys], rtol=1e-12, atol=1e-12 * np.abs(jac).max()
        )
        np.testing.assert_allclose(jac_t_b, jac_t, rtol=1e-12, atol=1e-12 * np.abs(jac).max())
        np.testing.assert_allclose(f0_b, f0, rtol=1e-13, atol=1e-13 * np.abs(f0).max())


@pytest.mark.parametrize("config", ["flexion", "finger"])
def test_plant_jacobian_by_leaves_matches_jacfwd(config):
    """The env integrator's Jacobian (`jaxphal.plant.jacobian_by_leaves`: the plant's
    field linearised one state variable at a time, the others held fixed) equals one
    `jax.jacfwd` of the flat field, at a state off rest (MTUs taut and slack), and has
    the block structure `plant.advance` declares to ROS2."""
    from jax.flatten_util import ravel_pytree

    import jaxphal
    from jaxphal import plant
    from jaxphal.plant import _indices

    params = jaxphal.load_config(config).params
    y0 = plant.rest(params)
    flat0, unravel = ravel_pytree(y0)
    rng = np.random.default_rng(0)
    flat = flat0 + 1e-3 * rng.normal(size=flat0.shape) * (1.0 + np.abs(flat0))
    f_cf = jnp.asarray(rng.uniform(0.0, 0.05, params.n_mtu))
    rates = lambda y: ravel_pytree(plant.rates(y, f_cf, params))[0]  # noqa: E731
    dense = np.asarray(jax.jit(jax.jacfwd(lambda z: rates(unravel(z))))(flat))
    by_leaves = np.asarray(jax.jit(plant.jacobian_by_leaves(rates, y0))(flat))
    q_se = np.asarray(unravel(flat).mtu.q_se)
    assert np.any(q_se > 0) and np.any(q_se < 0)
    assert len(jax.tree_util.tree_leaves(y0)) == 8 and np.count_nonzero(dense) > flat.size
    np.testing.assert_allclose(by_leaves, dense, rtol=1e-12, atol=1e-12 * np.abs(dense).max())
    # What `plant.advance` tells ROS2 (`blocks`): the bodies, first, depend on the MTUs
    # only through the SE extensions (the kinks).
    n_body = ravel_pytree(y0.real)[0].size
    assert np.array_equal(_indices(y0, lambda y: y.real), np.arange(n_body))
    q_se = _indices(y0, lambda y: y.mtu.q_se)
    others = np.setdiff1d(np.arange(n_body, flat.size), q_se)
    assert np.any(dense[:n_body, q_se]) and not np.any(dense[:n_body, others])
    # ... and with the SE columns out, each MTU's states couple to no other MTU's (the
    # MTU block's `groups`: states ordered q_se, q_pe, p_dm, each by MTU).
    mtu = dense[n_body:, n_body:].copy()
    mtu[:, q_se - n_body] = 0.0
    which = np.arange(mtu.shape[0]) % q_se.size
    same = which[:, None] == which[None, :]
    assert np.any(mtu[same & ~np.eye(same.shape[0], dtype=bool)]) and not np.any(mtu[~same])
