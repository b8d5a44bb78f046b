"""pytest-benchmark micro-benchmarks of the iLQG backward pass (not part of the CI tests).

Run with ``pytest benchmarks/test_bench_ilqg.py --benchmark-enable`` (the default
options disable benchmarks; ``testpaths`` is ``tests``). Problem: T=100, dX=32,
dU = 6 (the paper's wrench action) and 7 (torques), float32, compiled once per
parameter set (compilation excluded).
"""

from __future__ import annotations

import sys
from pathlib import Path

import vicjax  # noqa: F401  (XLA flags before jax starts)

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_ilqg as B  # noqa: E402  (sets one BLAS thread, loads the NumPy reference)

from vicjax import ilqg  # noqa: E402

T, DX = 100, 32


@pytest.fixture(scope="module", params=[6, 7], ids=lambda d: f"dU{d}")
def problem(request):
    p = B.problem(T, DX, request.param)
    return p, B.to_jax(p, np.float32)


def _run(benchmark, f, *args):
    jax.block_until_ready(f(*args))  # compile outside the timing
    benchmark(lambda: jax.block_until_ready(f(*args)))


_ON_GPU = jax.default_backend() == "gpu"
METHODS = ["scan", "fused", "parallel"] + [
    pytest.param("kernel", marks=pytest.mark.skipif(not _ON_GPU, reason="compiled on a GPU only (interpreted elsewhere)"))]


@pytest.mark.parametrize("method", METHODS)
def test_backward_pass_single(benchmark, problem, method):
    _, tree = problem
    f = jax.jit(lambda d, c, r, e: ilqg.backward_pass(d, c, r, e, method=method))
    _run(benchmark, f, *tree, jnp.float32(1.0))


@pytest.mark.parametrize("batch", [64, pytest.param(8192, marks=pytest.mark.skipif(not _ON_GPU, reason="GPU size"))])
def test_backward_pass_batch(benchmark, problem, batch):
    """``method="auto"`` under ``jax.vmap`` (on a GPU: the one-kernel pass)."""
    _, tree = problem
    tb = B.batch_of(tree, batch, jax.random.key(0))
    f = jax.jit(jax.vmap(lambda d, c, r, e: ilqg.backward_pass(d, c, r, e)))
    _run(benchmark, f, *tb, jnp.ones((batch,), jnp.float32))


def test_cstep_update(benchmark, problem):
    _, tree = problem
    f = jax.jit(lambda d, c, r, k, e: ilqg.update_with_info(d, c, r, k, e))
    _run(benchmark, f, *tree, jnp.float32(0.2 * T), jnp.float32(1.0))


def test_numpy_reference_backward(benchmark, problem):
    p, _ = problem
    rchol = np.stack([np.linalg.cholesky(S) for S in p["rcov"]])
    benchmark(lambda: B.R.backward(p["Fm"], p["fv"], p["Cm"], p["cv"], p["rK"], p["rk"], rchol, 1.0))
