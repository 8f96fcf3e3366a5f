"""LU factorisation and solves for the implicit solvers.

The factorisation returns LAPACK's row permutation once (`jax.lax.linalg.lu`) and every
solve applies it as one gather. `jax.scipy.linalg.lu_solve` (and so `lineax.LU`)
rebuilds the permutation from the pivots on every call instead: a sequential loop over
the rows, dozens of tiny kernels per solve, which took about a third of a vmapped Rodas4
step (six solves per step).

jaxlib's batched CPU LU spreads a batch over XLA's intra-op thread pool and blocks on
it, which deadlocks once every pool thread runs a device's share (one thread per core,
so two CPU devices on two cores already hang; so do two independent batched LUs in one
program on one device, which XLA runs at once). The memberwise variants make the same
LAPACK call per member, hence the same numbers, one member at a time.
"""

from __future__ import annotations

import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import lineax as lx
from jax.custom_batching import custom_vmap
from lineax._solver.misc import pack_structures, ravel_vector, unravel_solution  # pinned range


def _one_at_a_time(fn):
    """`fn` whose vmap rule loops over the batch (`lax.map`) instead of batching it."""

    @custom_vmap
    def mapped(*args):
        return fn(*args)

    @mapped.def_vmap
    def rule(axis_size, in_batched, *args):
        args = tuple(a if b else jnp.broadcast_to(a, (axis_size, *jnp.shape(a)))
                     for a, b in zip(args, in_batched))
        out = jax.lax.map(lambda xs: mapped(*xs), args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return mapped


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


_memberwise_factor = _one_at_a_time(_factor)
_memberwise_solve = {
    trans: _one_at_a_time(lambda lu, perm, b, trans=trans: _solve(lu, perm, b, trans))
    for trans in (0, 1)
}


def lu_factor(a, memberwise: bool = False):
    """(lu, perm) of a square matrix: L and U packed as LAPACK's getrf, a[perm] = L U."""
    return _memberwise_factor(a) if memberwise else _factor(a)


def lu_solve(factors, b, memberwise: bool = False, trans: int = 0):
    """Solve a x = b (a^T x = b for trans=1) from `lu_factor(a)`."""
    lu, perm = factors
    return _memberwise_solve[trans](lu, perm, b) if memberwise else _solve(lu, perm, b, trans)


class LU(lx.LU):
    """`lineax.LU` with the permutation formed once per factorisation (see the module
    docstring); `memberwise=True` factorises and solves one member at a time when vmapped.
    """

    memberwise: bool = eqx.field(static=True, default=False)

    def init(self, operator, options):
        del options
        if operator.in_size() != operator.out_size():
            raise ValueError("LU: the operator must be square")
        factors = lu_factor(operator.as_matrix(), self.memberwise)
        return factors, pack_structures(operator), eqxi.Static(False)

    def compute(self, state, vector, options):
        factors, structures, transpose = state
        b = ravel_vector(vector, structures)
        x = lu_solve(factors, b, self.memberwise, 1 if transpose.value else 0)
        return unravel_solution(x, structures), lx.RESULTS.successful, {}
