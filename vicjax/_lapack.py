"""Work around a deadlock in jaxlib 0.10's CPU LAPACK kernels, keeping LAPACK's speed.

The deadlock (jaxlib 0.10.2, 2-core x86-64, stacks read with gdb): a batched LAPACK call
(``lapack_spotrf_ffi``, ``lapack_strsm_ffi``, ...) splits its batch over XLA:CPU's
intra-op thread pool (``jax::ParallelBatchMap``) and blocks the pool thread it runs on
until the pieces finish; when the thunk executor runs as many such calls at once as the
pool has threads, every thread waits and none works. Without this module the linear
MDGPS job hangs at iteration 2 (0 of 7 runs finished), and so do MJX training runs (MJX's
Newton solver uses ``cho_factor``). ``--xla_cpu_multi_thread_eigen=false`` and ``OPENBLAS_NUM_THREADS=1`` do
not prevent it. Other projects report the same stall (``BlockingCounter::Wait`` under
``ParallelBatchMap`` in ``lapack_dpotrf_ffi`` and ``gtsv``); jaxlib 0.11.1+ compiles this
parallel path out of open-source builds.

When does a kernel fan out? Read from the kernels' machine code (jaxlib 0.10.2,
``jaxlib/cpu/_lapack.so``; ``CholeskyFactorization``, ``TriMatrixEquationSolver`` and
``LuDecomposition`` all do the same): with ``B`` matrices of cost ``c`` each,
``ParallelBatchMap`` runs the whole batch *inline on the calling thread* unless the pool
has at least 2 threads and ``B * c >= 200000`` (:data:`PARALLEL_COST`), where ``c`` is
``n^3 // 3`` for ``potrf``, ``m * n * k`` for ``trsm`` (``b`` of shape ``[m, n]``, ``k`` the
triangle's order) and ``m * n * min(m, n)`` for ``getrf``. An inline call never waits on
the pool, so it cannot take part in the deadlock.

:func:`apply` (``import vicjax`` calls it) therefore re-registers the CPU lowerings of
``cholesky``, ``triangular_solve`` and ``lu`` (and of ``eigh``, with chunks of one
matrix, as its cost rule was not read): a batch whose total cost is below the threshold
lowers to the original LAPACK call; a larger batch lowers to a ``while`` loop over chunks
of at most ``(PARALLEL_COST - 1) // c`` matrices (at least one), each chunk the original
LAPACK custom call, so every call runs inline. Results are LAPACK's (the same kernel per
matrix; ``tests/test_lapack_workaround.py`` compares them with NumPy / SciPy); a
non-positive-definite matrix still gives a NaN factor (JAX's contract, which
``vicjax.ilqg`` and ``vicjax._linalg.robust_cholesky`` test with ``isfinite``). Cost: the
batch runs on one thread. On a 2-core x86-64 CPU, Cholesky of ``[100, 70, 70]`` float32
takes 1.2-1.5 ms as one batched LAPACK call and 2.0 ms as this loop (XLA's HLO Cholesky:
116-119 ms); triangular solves with ``[100, 70, 70]`` on both sides 3.3 / 3.5 ms (HLO:
5.5 ms). GPU lowerings are untouched.

Environment: ``VICJAX_KEEP_LAPACK=1`` leaves JAX's lowerings alone (deadlock-prone on
jaxlib 0.10).
"""

from __future__ import annotations

import math
import os
import warnings
from typing import Callable

from vicjax import _xla

#: A LAPACK kernel of jaxlib 0.10 fans its batch out over the pool when the batch's
#: total cost (see the module docstring) reaches this (read from the machine code).
PARALLEL_COST: int = 200_000

_applied: bool = False
_originals: dict = {}


def needed() -> bool:
    """Whether the workaround applies to the installed jaxlib (and was not opted out)."""
    if os.environ.get("VICJAX_KEEP_LAPACK", "") not in ("", "0"):
        return False
    return _xla.flags_supported()


def chunk_size(cost_per_matrix: int) -> int:
    """Most matrices of cost ``cost_per_matrix`` one LAPACK call may take and stay inline."""
    return max(1, (PARALLEL_COST - 1) // max(int(cost_per_matrix), 1))


# Per-matrix cost of each kernel, as jaxlib 0.10.2's ParallelBatchMap heuristic counts it.
def _cholesky_cost(avals_in, params) -> int:
    n = avals_in[0].shape[-1]
    return n * n * n // 3


def _trsm_cost(avals_in, params) -> int:
    m, n = avals_in[1].shape[-2:]
    k = m if params.get("left_side", False) else n
    return m * n * k


def _lu_cost(avals_in, params) -> int:
    m, n = avals_in[0].shape[-2:]
    return m * n * min(m, n)


def _one_per_call(avals_in, params) -> int:
    return PARALLEL_COST  # chunks of one matrix: always inline, whatever the kernel's rule


def _batch_loop(prim, batch_shape, chunk: int, avals_out, params) -> Callable:
    """A traceable function binding ``prim`` on chunks of ``chunk`` matrices in a while loop."""
    import jax
    import jax.numpy as jnp

    nb = len(batch_shape)
    total = math.prod(batch_shape)

    def call(*xs):
        out = prim.bind(*xs, **params)
        return list(out) if prim.multiple_results else [out]

    def fn(*args):
        flat = [a.reshape((total,) + a.shape[nb:]) for a in args]
        n_full, rest = divmod(total, chunk)
        pieces = []
        if n_full:
            # lax.map (a scan) over chunks; chunks of one are passed unbatched, [n, n] rather
            # than [1, n, n] (~25% faster at 99 x [70, 70], measured).
            if chunk == 1:
                head = [a[:n_full] for a in flat]
            else:
                head = [a[: n_full * chunk].reshape((n_full, chunk) + a.shape[1:]) for a in flat]
            mapped = jax.lax.map(lambda xs: call(*xs), head)
            if chunk > 1:
                mapped = [m.reshape((n_full * chunk,) + m.shape[2:]) for m in mapped]
            pieces.append(mapped)
        if rest:
            pieces.append(call(*(a[n_full * chunk :] for a in flat)))
        outs = [ps[0] if len(ps) == 1 else jnp.concatenate(ps) for ps in zip(*pieces)]
        outs = [o.reshape(tuple(batch_shape) + o.shape[1:]) for o in outs]
        return outs if prim.multiple_results else outs[0]

    return fn


def _chunked_rule(prim, original, cost: Callable) -> Callable:
    """CPU lowering rule: ``original`` for an inline-sized batch, else a loop of inline chunks."""
    from jax._src.interpreters import mlir

    def rule(ctx, *args, **params):
        avals_in = ctx.avals_in
        batch_shape = tuple(avals_in[0].shape[:-2])
        chunk = chunk_size(cost(avals_in, params))
        if math.prod(batch_shape) <= chunk or not all(isinstance(d, int) for d in batch_shape):
            return original(ctx, *args, **params)
        fn = _batch_loop(prim, batch_shape, chunk, ctx.avals_out, params)
        return mlir.lower_fun(fn, multiple_results=prim.multiple_results)(ctx, *args)

    return rule


def _primitives():
    """``[(primitive, per-matrix cost rule)]`` the loop lowering covers."""
    from jax._src.lax import linalg as lax_linalg

    return [
        (lax_linalg.cholesky_p, _cholesky_cost),
        (lax_linalg.triangular_solve_p, _trsm_cost),
        (lax_linalg.lu_p, _lu_cost),
        (lax_linalg.eigh_p, _one_per_call),
    ]


def _original_cpu_rule(prim):
    """JAX's own CPU lowering rule of ``prim`` (remembered before the first re-registration)."""
    from jax._src.interpreters import mlir

    if prim not in _originals:
        _originals[prim] = mlir._platform_specific_lowerings["cpu"][prim].rule
    return _originals[prim]


def apply() -> bool:
    """Register the deadlock-free CPU lowerings (see the module docstring); idempotent.

    Returns:
      Whether the lowerings are installed: False when not needed / opted out (or when
      JAX's private lowering registry moved, with a warning).
    """
    global _applied
    if _applied or not needed():
        return _applied
    try:
        from jax._src.interpreters import mlir

        rules = [(p, _chunked_rule(p, _original_cpu_rule(p), cost)) for p, cost in _primitives()]
        for p, rule in rules:
            mlir.register_lowering(p, rule, platform="cpu")
    except Exception as err:  # pragma: no cover - private JAX API moved
        warnings.warn(
            f"vicjax could not route CPU LAPACK calls around jaxlib's batch thread pool ({err!r}); "
            "batched CPU Cholesky calls may deadlock on machines with few cores.",
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    _applied = True
    return True
