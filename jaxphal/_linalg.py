"""LU factorisation and solves that can loop over a vmapped batch instead of batching it.

jaxlib's batched CPU LU spreads a batch over XLA's intra-op thread pool and blocks on
it, which deadlocks once every pool thread runs a device's share (one thread per core,
so two CPU devices on two cores already hang; so do two independent batched LUs in one
program on one device, which XLA runs at once). The memberwise variants make the same
LAPACK call per member, hence the same numbers, one member at a time.
"""

from __future__ import annotations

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


def _solve(lu, piv, b, trans):
    return jax.scipy.linalg.lu_solve((lu, piv), b, trans=trans)


_memberwise_factor = _one_at_a_time(jax.scipy.linalg.lu_factor)
_memberwise_solve = {
    trans: _one_at_a_time(lambda lu, piv, b, trans=trans: _solve(lu, piv, b, trans))
    for trans in (0, 1)
}


def lu_factor(a, memberwise: bool = False):
    """(lu, piv) of a square matrix, as `jax.scipy.linalg.lu_factor`."""
    return _memberwise_factor(a) if memberwise else jax.scipy.linalg.lu_factor(a)


def lu_solve(factors, b, memberwise: bool = False, trans: int = 0):
    """Solve a x = b (a^T x = b for trans=1) from `lu_factor(a)`."""
    lu, piv = factors
    return _memberwise_solve[trans](lu, piv, b) if memberwise else _solve(lu, piv, b, trans)


class MemberwiseLU(lx.LU):
    """`lineax.LU` that, when vmapped, factorises and solves one member at a time."""

    def init(self, operator, options):
        del options
        if operator.in_size() != operator.out_size():
            raise ValueError("MemberwiseLU: the operator must be square")
        return lu_factor(operator.as_matrix(), True), pack_structures(operator), eqxi.Static(False)

    def compute(self, state, vector, options):
        factors, structures, transpose = state
        b = ravel_vector(vector, structures)
        x = lu_solve(factors, b, True, 1 if transpose.value else 0)
        return unravel_solution(x, structures), lx.RESULTS.successful, {}
