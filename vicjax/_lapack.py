"""Work around a deadlock in jaxlib 0.10's CPU LAPACK kernels.

Seen here with gdb (jaxlib 0.10.2, 2-core x86-64): a batched Cholesky (``lapack_spotrf_ffi``)
splits its batch over XLA:CPU's intra-op thread pool (``jax::ParallelBatchMap``) and
blocks a pool thread until the pieces finish; when the thunk executor runs two such
calls at once on a 2-thread pool, every thread waits and none works. The hang was
deterministic in the linear MDGPS job (iteration 2) and appeared in MJX training runs
(MJX's Newton solver uses ``cho_factor``). ``--xla_cpu_multi_thread_eigen=false`` and
``OPENBLAS_NUM_THREADS=1`` do not prevent it.

:func:`apply` makes JAX lower ``cholesky`` and ``triangular_solve`` on the CPU to XLA's own
HLO ops (expanded by the compiler into loops, as on TPUs) instead of the LAPACK custom
calls, for jaxlib <= 0.10. Results agree to float rounding (tests); the HLO Cholesky is
slower on large batches of big matrices (~50x at [100, 70, 70] here), a price paid for not
hanging. GPU lowerings are untouched. ``VICJAX_KEEP_LAPACK=1`` opts out.
"""

from __future__ import annotations

import os
import warnings

from vicjax import _xla

_applied = False


def needed() -> bool:
    """Whether the workaround applies to the installed jaxlib (and was not opted out)."""
    if os.environ.get("VICJAX_KEEP_LAPACK", "") not in ("", "0"):
        return False
    return _xla.flags_supported()


def apply() -> bool:
    """Register the HLO lowerings of cholesky / triangular_solve for the CPU; True if done."""
    global _applied
    if _applied or not needed():
        return _applied
    try:
        from jax._src.interpreters import mlir
        from jax._src.lax import linalg as lax_linalg

        mlir.register_lowering(lax_linalg.cholesky_p, lax_linalg._cholesky_lowering, platform="cpu")
        mlir.register_lowering(
            lax_linalg.triangular_solve_p, lax_linalg._triangular_solve_lowering, platform="cpu"
        )
    except Exception as err:  # pragma: no cover - private JAX API moved
        warnings.warn(
            f"vicjax could not route CPU Cholesky away from LAPACK ({err!r}); batched CPU "
            "Cholesky calls may deadlock on machines with few cores.",
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    _applied = True
    return True
