"""LU factorisation and solves for the implicit solvers.

The factorisation returns LAPACK's row permutation once (`jax.lax.linalg.lu`) and every
solve applies it as one gather. `jax.scipy.linalg.lu_solve` (and so `lineax.LU`)
rebuilds the permutation from the pivots on every call instead: a sequential loop over
the rows, dozens of tiny kernels per solve, which took about a third of a vmapped Rodas4
step (six solves per step).

`batching` picks how a vmapped (swept) solve runs on the batch:

- "vmap": JAX's own batching rules, differentiable in every mode. On CPU they call
  LAPACK once per member (getrf, then two trsv per solve); at the model's sizes, 24 and
  37, a solve costs 1.0 / 3.4 us a member, mostly call overhead.
- "cpu": the solves run as a loop over the columns, each iteration one multiply-add over
  the whole batch (`_substitute`): 0.75 / 1.4 us a member for a batch of 256. The LU
  stays LAPACK's. Same numbers as "vmap" to rounding, not bit for bit. `custom_vmap` has
  no reverse mode, so this is for sweeps, which never differentiate.
- "cpu-memberwise": as "cpu", with the LU factorised one member at a time. jaxlib's
  batched CPU LU spreads a batch over XLA's intra-op thread pool and blocks on it, which
  deadlocks once every pool thread runs a device's share (one thread per core, so two
  CPU devices on two cores already hang; so do two independent batched LUs in one
  program on one device, which XLA runs at once). One member at a time makes the same
  LAPACK call, hence the same numbers as "cpu".
"""

from __future__ import annotations

import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import lineax as lx
from jax.custom_batching import custom_vmap
from lineax._solver.misc import pack_structures, ravel_vector, unravel_solution  # pinned range


def _factor(a):
    lu, _, perm = jax.lax.linalg.lu(a)
    return lu, perm


def _solve(lu, perm, b, trans):
    """x with a x = b (trans=0) or a^T x = b (trans=1), where a[perm] = L U."""
    tri = jax.lax.linalg.triangular_solve
    x = b[:, None]
    if trans == 0:
        x = tri(lu, x[perm], left_side=True, lower=True, unit_diagonal=True)
        x = tri(lu, x, left_side=True, lower=False)
    else:
        x = tri(lu, x, left_side=True, lower=False, transpose_a=True)
        x = tri(lu, x, left_side=True, lower=True, unit_diagonal=True, transpose_a=True)
        x = jnp.zeros_like(x).at[perm].set(x)  # x[perm^-1]
    return x[:, 0]


def _substitute(cols, perm, b):
    """`_solve(lu, perm, b, 0)` for a batch on the last axis: cols[j] = lu[:, j] (n, n, B),
    perm and b (n, B). A loop over the columns (forward, then back substitution), each
    iteration one multiply-add over (n, B), vectorised across the batch."""
    n = cols.shape[0]
    rows = jnp.arange(n)[:, None]
    column = lambda a, j: jax.lax.dynamic_index_in_dim(a, j, keepdims=False)  # noqa: E731

    def lower(j, x):  # L has a unit diagonal
        return x - jnp.where(rows > j, column(cols, j), 0.0) * column(x, j)

    def upper(k, x):
        j = n - 1 - k
        c = column(cols, j)
        xj = column(x, j) / column(c, j)
        return jnp.where(rows == j, xj, x - jnp.where(rows < j, c, 0.0) * xj)

    x = jax.lax.fori_loop(0, n - 1, lower, jnp.take_along_axis(b, perm, axis=0))
    return jax.lax.fori_loop(0, n, upper, x)


def _broadcast(axis_size, in_batched, args):
    return tuple(
        a if b else jnp.broadcast_to(a, (axis_size, *jnp.shape(a)))
        for a, b in zip(args, in_batched)
    )


@custom_vmap
def _memberwise_factor(a):
    return _factor(a)


@_memberwise_factor.def_vmap
def _memberwise_factor_rule(axis_size, in_batched, a):
    (a,) = _broadcast(axis_size, in_batched, (a,))
    return jax.lax.map(_memberwise_factor, a), (True, True)


@custom_vmap
def _vectorised_solve(lu, perm, b):
    return _solve(lu, perm, b, 0)


@_vectorised_solve.def_vmap
def _vectorised_solve_rule(axis_size, in_batched, lu, perm, b):
    lu, perm, b = _broadcast(axis_size, in_batched, (lu, perm, b))
    # (B, n, n) -> (n, n, B) with cols[j] = lu[:, j]: XLA forms it once for every solve
    # with these factors (common subexpressions).
    return _substitute(jnp.transpose(lu, (2, 1, 0)), perm.T, b.T).T, True


BATCHING = ("vmap", "cpu", "cpu-memberwise")


def lu_factor(a, batching: str = "vmap"):
    """(lu, perm) of a square matrix: L and U packed as LAPACK's getrf, a[perm] = L U."""
    if batching not in BATCHING:
        raise ValueError(f"batching: {batching!r} is not one of {BATCHING}")
    return _memberwise_factor(a) if batching == "cpu-memberwise" else _factor(a)


def lu_solve(factors, b, batching: str = "vmap", trans: int = 0):
    """Solve a x = b (a^T x = b for trans=1) from `lu_factor(a)`."""
    lu, perm = factors
    if batching != "vmap" and trans == 0:
        return _vectorised_solve(lu, perm, b)
    return _solve(lu, perm, b, trans)


class LU(lx.LU):
    """`lineax.LU` with the permutation formed once per factorisation and a choice of
    `batching` (see the module docstring)."""

    batching: str = eqx.field(static=True, default="vmap")

    def init(self, operator, options):
        del options
        if operator.in_size() != operator.out_size():
            raise ValueError("LU: the operator must be square")
        factors = lu_factor(operator.as_matrix(), self.batching)
        return factors, pack_structures(operator), eqxi.Static(False)

    def compute(self, state, vector, options):
        factors, structures, transpose = state
        b = ravel_vector(vector, structures)
        x = lu_solve(factors, b, self.batching, 1 if transpose.value else 0)
        return unravel_solution(x, structures), lx.RESULTS.successful, {}


def small_lu_factor(a):
    """(lu, perm) of many small matrices a (..., k, k), as `lu_factor` gives for each
    (a[perm] = L U, partial pivoting, the first of equal pivots), by Gaussian elimination
    unrolled over the k columns in elementwise operations on the leading axes. For the
    solver's k <= 6 systems (per MTU, per tendon-kink pattern), where a LAPACK call for
    each system, and when vmapped for each member, costs more than its arithmetic."""
    k = a.shape[-1]
    cols = jnp.arange(k)
    rows = [a[..., i, :] for i in range(k)]
    perm = [jnp.full(a.shape[:-2], i) for i in range(k)]
    for j in range(k):
        for i in range(j + 1, k):  # row j ends up with the largest |a_ij|, i >= j
            take = jnp.abs(rows[i][..., j]) > jnp.abs(rows[j][..., j])
            rows[i], rows[j] = (
                jnp.where(take[..., None], *p) for p in ((rows[j], rows[i]), (rows[i], rows[j]))
            )
            perm[i], perm[j] = jnp.where(take, perm[j], perm[i]), jnp.where(take, perm[i], perm[j])
        for i in range(j + 1, k):  # eliminate below the pivot; keep the multiplier in L
            m = rows[i][..., j] / rows[j][..., j]
            rows[i] = jnp.where(
                cols > j,
                rows[i] - m[..., None] * rows[j],
                jnp.where(cols == j, m[..., None], rows[i]),
            )
    return jnp.stack(rows, -2), jnp.stack(perm, -1)


def small_lu_solve(factors, b):
    """x with a x = b (..., k) from `small_lu_factor(a)`, by substitution unrolled in
    elementwise operations."""
    lu, perm = factors
    k = lu.shape[-1]
    x = [sum(jnp.where(perm[..., i] == p, b[..., p], 0.0) for p in range(k)) for i in range(k)]
    for i in range(k):  # L has a unit diagonal
        x[i] = x[i] - sum(lu[..., i, j] * x[j] for j in range(i))
    for i in reversed(range(k)):
        x[i] = (x[i] - sum(lu[..., i, j] * x[j] for j in range(i + 1, k))) / lu[..., i, i]
    return jnp.stack(x, -1)


@custom_vmap
def _small_solve(a, b):
    return lu_solve(lu_factor(a), b)


@_small_solve.def_vmap
def _small_solve_rule(axis_size, in_batched, a, b):
    a, b = _broadcast(axis_size, in_batched, (a, b))
    return small_lu_solve(small_lu_factor(a), b), True


def small_solve(a, b):
    """x with a x = b for a small square a (k <= ~6): LAPACK's LU for one system (the
    fewest XLA ops), `small_lu_factor` when vmapped (where LAPACK runs member by member
    and each call costs more than its arithmetic). Differentiable in both modes: the
    derivatives come from `jax.lax.custom_linear_solve`, not through the solve."""
    return jax.lax.custom_linear_solve(
        lambda x: a @ x, b, lambda _, r: _small_solve(a, r), lambda _, r: _small_solve(a.T, r)
    )
