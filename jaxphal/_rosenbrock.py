"""Rosenbrock methods: Rodas4, an adaptive diffrax solver, and ROS2, a fixed-step
W-method for control intervals (`ros2`, used by `jaxphal.plant`).

Rodas4: Hairer & Wanner, Solving ODEs II (2nd ed., 1996), Sec. IV.7, with the
coefficients of their code RODAS in its transformed form: with W = I/(gamma h) - J,
J = df/dy(t0, y0) and f_t = df/dt(t0, y0),

    W k_i = f(t0 + c_i h, y0 + sum_j a_ij k_j) + sum_j (C_ij / h) k_j + d_i h f_t,

i = 1..6, y1 = y0 + sum_j a_6j k_j + k6 and error estimate k6 (an embedded order-3
solution). Order 4, L-stable, stiffly accurate; one Jacobian (J and f_t from
`jax.linearize`, applied to the unit vectors), one LU factorisation per step and no
Newton iterations, so a vmapped step is a fixed sequence of array operations with no
member waiting on another's iterations.
Dense output: RODAS's own interpolant of order 3, built from the stages
(`RodasInterpolation`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._linalg import lu_factor, lu_solve, small_lu_factor, small_lu_solve, small_solve

_GAMMA = 0.25  # Rodas4
_GAMMA_ROS2 = 1.0 + 0.5**0.5
_C = np.array([0.0, 0.386, 0.21, 0.63, 1.0, 1.0])  # stage times c_i
_D = np.array([0.25, -0.1043, 0.1035, -0.03620000000000023, 0.0, 0.0])  # d_i
_A = [  # a_ij, j < i (stage 6 adds k5 to stage 5's argument: a_6j = a_5j, a_65 = 1)
    [],
    [1.544],
    [0.9466785280815826, 0.2557011698983284],
    [3.314825187068521, 2.896124015972201, 0.9986419139977817],
    [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950],
    [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950, 1.0],
]
_H = np.array(
    [  # dense output: c2 = sum_j H[0, j] k_j, c3 = sum_j H[1, j] k_j (RODAS's D2j, D3j)
        [
            10.12623508344586,
            -7.487995877610167,
            -34.80091861555747,
            -7.992771707568823,
            1.025137723295662,
        ],
        [
            -0.6762803392801253,
            6.087714651680015,
            16.43084320892478,
            24.76722511418386,
            -6.594389125716872,
        ],
    ]
)
_CC = [  # C_ij, j < i
    [],
    [-5.6688],
    [-2.430093356833875, -0.2063599157091915],
    [-0.1073529058151375, -9.594562251023355, -20.47028614809616],
    [7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160],
    [
        8.083246795921522,
        -7.981132988064893,
        -31.52159432874371,
        16.31930543123136,
        -6.058818238834054,
    ],
]


def _after(x, dep):
    """`x`, made to depend on `dep` (x + 0 * dep; XLA does not fold a float 0 * d), so a
    batched LAPACK call on `x` runs after the one that made `dep`: two at once deadlock
    jaxlib's CPU kernels (see `jaxphal._linalg`)."""
    return x + 0.0 * dep


def jacobian_by_parts(fn, parts, n: int | None = None):
    """fn(parts) (a 1-D array) and its Jacobian with respect to the first `n` (default
    all) of the 1-D `parts`, concatenated: one linearisation per part with the others
    held fixed, so each part's linear map leaves out every operation that does not
    depend on that part (the models' fields split by state variable: docs/performance.md)."""
    n = len(parts) if n is None else n
    value, columns = None, []
    for i in range(n):
        z0 = parts[i]
        value, lin = jax.linearize(lambda z, i=i: fn((*parts[:i], z, *parts[i + 1 :])), z0)
        columns.append(jax.vmap(lin, out_axes=1)(jnp.eye(z0.size, dtype=z0.dtype)))
    return value, jnp.concatenate(columns, axis=1)


class RodasInterpolation(dfx.AbstractLocalInterpolation):
    """RODAS's dense output over a step [t0, t1], order 3 and built from the stages:
    y(t0 + s h) = (1 - s) y0 + s (y1 + (1 - s) (c2 + s c3)) (Hairer & Wanner, Sec.
    IV.7). Unlike a cubic Hermite it needs no f(y1), whose stiff components (the SE
    springs, ~6 us) magnify the step's rounding: the Hermite cubic put the interpolated
    F_SE up to 1.3% of max F_CF off F_CF in circumduction (measured), this one 1.7e-4, as
    Kvaerno5 or steps clipped to the save grid do, at the same step count and one field
    evaluation per step fewer."""

    t0: float
    t1: float
    y0: jax.Array
    y1: jax.Array
    c2: jax.Array
    c3: jax.Array

    def evaluate(self, t0, t1=None, left=True):
        del left
        if t1 is not None:
            return self.evaluate(t1) - self.evaluate(t0)
        s = (t0 - self.t0) / (self.t1 - self.t0)
        return (1 - s) * self.y0 + s * (self.y1 + (1 - s) * (self.c2 + s * self.c3))


class Rodas4(dfx.AbstractAdaptiveSolver):
    """Rodas4 for an `ODETerm` whose state is a 1-D array (see the module docstring).

    `blocks` = (b_1, ..., b_m) declares the Jacobian block lower triangular: y[:b_1]
    evolves on its own, y[b_1:b_2] depends only on y[:b_2], and so on, and y[b_m:] is a
    quadrature that nothing depends on (its Jacobian columns are zero). W is then
    factorised block by block (m LUs, the quadrature block is I / (gamma h)) and the
    stages solved by forward substitution over the blocks: the same numbers as one LU up
    to rounding, at a fraction of the cost. The default () is one dense block.
    `block_field(t, (y[:b_1], y[b_1:b_2], ..., y[b_m:]), args)`, if given, is the same
    vector field taking the state as a tuple of its blocks: the Jacobian is then
    linearised block by block with the other blocks held fixed, so each block's linear
    map leaves out what does not depend on that block (a quarter cheaper for the model).
    `batching` picks how a vmapped step factorises and solves (`jaxphal._linalg`):
    "vmap" (JAX's rules), "cpu" (solves vectorised across the batch, for CPU sweeps) or
    "cpu-memberwise" (also the LU one member at a time, for several CPU devices at once).
    """

    term_structure: ClassVar = dfx.ODETerm
    interpolation_cls: ClassVar = RodasInterpolation
    batching: str = eqx.field(static=True, default="vmap")
    blocks: tuple[int, ...] = eqx.field(static=True, default=())
    block_field: Callable | None = eqx.field(static=True, default=None)

    def order(self, terms):
        return 4

    def error_order(self, terms):
        return 4  # the error estimate k6 is O(h^4)

    def init(self, terms, t0, t1, y0, args):
        if jnp.ndim(y0) != 1:
            raise ValueError(f"Rodas4: the state must be a 1-D array, got shape {jnp.shape(y0)}")
        b = self.blocks
        if b and not (0 < b[0] and all(x < y for x, y in zip(b, b[1:])) and b[-1] <= y0.size):
            raise ValueError(f"Rodas4: blocks {b} must increase within (0, {y0.size}]")
        return None

    def _linear_solver(self, jac, h):
        """solve(r) = W^-1 r for W = I / (gamma h) - jac, block by block."""
        n = jac.shape[0]
        bounds = self.blocks or (n,)
        eye = jnp.eye(n, dtype=jac.dtype) / (_GAMMA * h)
        solve_blocks = _block_lower(
            lambda lo, hi: eye[lo:hi, lo:hi] - jac[lo:hi, lo:hi],
            lambda lo, hi: jac[lo:hi, :lo],
            bounds,
            self.batching,
        )

        def solve(r):
            x = solve_blocks(r)
            if bounds[-1] < n:  # the quadrature: W = I / (gamma h) there
                tail = r[bounds[-1] :] + jnp.sum(jac[bounds[-1] :] * x, axis=1)
                x = jnp.concatenate([x, (_GAMMA * h) * tail])
            return x

        return solve

    def _jacobian(self, f, t0, y0, args):
        """f(t0, y0), [df/dt | df/dy] without the quadrature's (zero) columns."""
        t0 = jnp.asarray(t0, y0.dtype)[None]
        if self.block_field is None:  # one linearisation in (t, y)
            n_cols = (self.blocks or (y0.size,))[-1]
            f0, lin = jax.linearize(lambda ty: f(ty[0], ty[1:]), jnp.concatenate([t0, y0]))
            return f0, jax.vmap(lin, out_axes=1)(jnp.eye(n_cols + 1, y0.size + 1, dtype=y0.dtype))
        bounds = (0, *self.blocks, y0.size)
        parts = [y0[lo:hi] for lo, hi in zip(bounds, bounds[1:])]
        # t joins the first part; the quadrature (the last part) gets no columns.
        parts = [jnp.concatenate([t0, parts[0]]), *parts[1:]]
        n = len(parts) - 1
        return jacobian_by_parts(
            lambda ps: self.block_field(ps[0][0], (ps[0][1:], *ps[1:]), args), parts, n
        )

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        h = t1 - t0
        f = lambda t, y: terms.vf(t, y, args)
        f0, jac_ty = self._jacobian(f, t0, y0, args)
        f_t, jac = jac_ty[:, 0], jac_ty[:, 1:]
        solve = self._linear_solver(jac, h)
        ks = []
        for i in range(6):
            y = y0 + sum(a * k for a, k in zip(_A[i], ks))
            fi = f0 if i == 0 else f(t0 + _C[i] * h, y)
            rhs = fi + sum(c * k for c, k in zip(_CC[i], ks)) / h
            if _D[i]:
                rhs = rhs + (_D[i] * h) * f_t
            ks.append(solve(rhs))
        y1 = y + ks[5]
        y_error = ks[5]
        ok = jnp.all(jnp.isfinite(y1))
        # A non-finite stage (e.g. a step into a region where the field overflows) is a
        # rejected step with an infinite error, so the controller shrinks the step.
        y1 = jnp.where(ok, y1, y0)
        y_error = jnp.where(ok, y_error, jnp.inf)
        c2, c3 = (jnp.where(ok, sum(w * k for w, k in zip(row, ks)), 0.0) for row in _H)
        dense = dict(y0=y0, y1=y1, c2=c2, c3=c3)
        return y1, y_error, dense, None, dfx.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)


def _block_lower(diagonal, below, bounds, batching: str = "vmap", groups: int = 0):
    """solve(r) = W^-1 r[:bounds[-1]] for a W block lower triangular at `bounds` (0 <
    b_1 < ... < b_m), given its diagonal blocks `diagonal(lo, hi)` = W[lo:hi, lo:hi] and
    `below(lo, hi)` = -W[lo:hi, :lo]: the blocks factorised one after the other (see
    `_after`), then forward substitution. `groups` = g > 0 declares the last block g
    independent k x k systems interleaved with stride g (component i of each of its k
    leaves of g couples only to component i of the others): they are factorised and
    solved together in elementwise operations (`small_lu_factor`)."""
    spans = list(zip((0, *bounds[:-1]), bounds))
    factors, last = [], None  # last: a scalar of the latest LAPACK factorisation
    for s, (lo, hi) in enumerate(spans):
        w = diagonal(lo, hi)
        if groups and s == len(spans) - 1:
            k = (hi - lo) // groups
            at = np.arange(groups)
            factors.append(small_lu_factor(w.reshape(k, groups, k, groups)[:, at, :, at]))
            continue
        if last is not None:
            w = _after(w, last)
        factors.append(lu_factor(w, batching))
        last = factors[-1][0][0, 0]

    def solve(r):
        if len(factors) > 1:
            r = _after(r, last)
        xs = []
        for s, ((lo, hi), lu) in enumerate(zip(spans, factors)):
            ri = r[lo:hi]
            if xs:  # - W[block, :lo] x[:lo], written out (no batched dot)
                ri = ri + jnp.sum(below(lo, hi) * jnp.concatenate(xs), axis=1)
            if groups and s == len(spans) - 1:  # (k, g) -> g systems of k -> back
                xs.append(small_lu_solve(lu, ri.reshape(-1, groups).T).T.ravel())
            else:
                xs.append(lu_solve(lu, ri, batching))
        return jnp.concatenate(xs)

    return solve


def ros2(
    f, t0, y0, dt, n_sub: int, kinks=(), flag_iters: int = 2, jacobian=None, blocks=(), groups=0
):
    """y(t0 + dt) from the 1-D state y0 by `n_sub` ROS2 substeps of f(t, y) = dy/dt.

    ROS2 is the two-stage L-stable Rosenbrock-W method of Verwer, Spee, Blom and
    Hundsdorfer (SIAM J. Sci. Comput. 20, 1999), gamma = 1 + 1/sqrt(2), h = dt / n_sub:

        (I - gamma h J) k1 = f(y_n)
        (I - gamma h J) k2 = f(y_n + h k1) - 2 k1
        y_{n+1} = y_n + h (3 k1 + k2) / 2

    Second order for *any* matrix J (a W-method), so J = df/dy(t0, y0) is formed and
    factorised once and reused by every substep: one LU and two evaluations of f per
    substep, no Newton iterations, so a fixed cost (what a batched `lax.scan` wants).

    `kinks` (static indices) marks components q that enter f only through max(q, 0)
    (the tension-only SE springs). Their Jacobian columns switch between 0 (slack) and
    the taut stiffness at q = 0, and a W with the wrong one is what makes a fixed-step
    scheme blow up when a free-end mass snaps a slack tendon taut. So those columns C
    are taken taut once (q -> max(q, tiny) leaves f unchanged to first order and puts
    each max() on its sloped side), the rest A of W is factorised once, and every stage
    picks its own slack/taut flags m (taut where q + h k_q > 0, q taken at the stage's
    argument y_n or y_n + h k1, iterated `flag_iters` times) and solves
    (A - gamma h C diag(m) E^T) k = r by the Woodbury identity: one k x k solve per flag
    pattern. The flags change stability, not the order.

    `jacobian(y)`, if given, is df/dy(t0, y) (say from `jacobian_by_parts`); the default is
    `jax.jacfwd` of f. `blocks` (static bounds, with kinks) declares A block lower
    triangular: y[:b_1] does not depend on the rest but through the kinks, and so on
    (the plant's bodies feel their MTUs only through the SE tensions). A is then
    factorised block by block, as in Rodas4. `groups` = g > 0 declares the last block g
    independent small systems interleaved with stride g (the MTUs, each coupled to no
    other once its SE column is a kink), factorised and solved in elementwise operations
    (`jaxphal._linalg.small_lu_factor`); the k x k flag systems are too when vmapped
    (`jaxphal._linalg.small_solve`).
    """
    h = dt / n_sub
    gh = _GAMMA_ROS2 * h
    idx = np.asarray(kinks, dtype=int)
    eye = jnp.eye(y0.size, dtype=y0.dtype)
    jac_at = jacobian or (lambda y: jax.jacfwd(lambda z: f(t0, z))(y))
    if idx.size == 0:
        lu = lu_factor(eye - gh * jac_at(y0))

        def stage(x, r):
            return lu_solve(lu, r)
    else:
        jac = jac_at(y0.at[idx].set(jnp.maximum(y0[idx], 1e-300)))
        a = eye - gh * jac.at[:, idx].set(0.0)
        a_solve = _block_lower(
            lambda lo, hi: a[lo:hi, lo:hi],
            lambda lo, hi: -a[lo:hi, :lo],
            (*blocks, y0.size),
            groups=groups,
        )
        z = jax.vmap(a_solve, 1, 1)(jac[:, idx])  # A^-1 C, (n, k)
        g = gh * z[idx]  # gamma h E^T A^-1 C, (k, k)
        eye_k = jnp.eye(idx.size, dtype=y0.dtype)

        def flagged(m, uq):  # k_q for taut flags m
            return small_solve(eye_k - g * m[None, :], uq)

        def stage(x, r):  # k with W k = r, the flags from q = x[kinks]
            # After z: vmapped, the two are batched LAPACK solves that XLA may run at
            # once, which deadlocks (a 64-env finger vector env hung in its first step).
            u = a_solve(_after(r, z[:, 0]))
            q, uq = x[idx], u[idx]
            m = q > 0
            for _ in range(flag_iters):
                m = q + h * flagged(m, uq) > 0
            return u + gh * (z @ jnp.where(m, flagged(m, uq), 0.0))

    def substep(i, x):
        t = t0 + i * h
        k1 = stage(x, f(t, x))
        x1 = x + h * k1
        k2 = stage(x1, f(t + h, x1) - 2.0 * k1)
        return x + h * (1.5 * k1 + 0.5 * k2)

    return jax.lax.fori_loop(0, n_sub, substep, y0)
