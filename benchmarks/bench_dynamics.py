"""Benchmark of the dynamics fit with the GMM prior (vicjax.dynamics, vicjax.gmm).

Prints a markdown table; ``--out FILE.json`` also writes every figure with the device
name and versions. Runs on whatever ``jax.devices()[0]`` is.

    python benchmarks/bench_dynamics.py            # full size: T=100, dX=32, dU=6, N=4, 20, 100
    python benchmarks/bench_dynamics.py --quick    # T=20, N=4, 20
    python benchmarks/bench_dynamics.py --out dynamics.json
    python benchmarks/bench_dynamics.py --ref-threads 0   # reference with the BLAS default threads

Measured, for each N (rollouts per iteration), with a buffer of ``M = max(20, N)``
rollouts (the reference keeps the last 20) and ``K = 20`` clusters over
``D = 2 dX + dU = 70``-dimensional tuples (``M (T-1)`` of them):

1. ``fit_dynamics`` with the prior (the per-step GMM evaluation at each step's N
   samples + the NIW fit, all T steps) vs a NumPy transcription of the reference loop
   (``DynamicsLRPrior.fit`` -> ``DynamicsPriorGMM.eval`` -> ``GMM.inference`` ->
   ``gauss_fit_joint_prior``, float64, as the reference runs);
2. one GMM refit on the buffer: ``EM_ITERS`` EM iterations at a fixed count (tolerance
   off, so both sides do the same work), JAX ``update_prior`` (fresh seeding + EM) vs the
   reference's ``GMM.update`` loop from a random assignment;
3. a warm-started JAX refit (``update_prior`` again on the same buffer, tolerance 1e-5,
   as in training) for scale.

Timings: best (minimum) wall time over repeated calls after ``block_until_ready``, in
interleaved rounds (JAX, reference, JAX, ...), compilation excluded (reported separately). JAX runs in its default float32; the NumPy reference in float64 (what the
reference does). On a shared CPU the figures are noisy: the baseline is timed in the
same process, interleaved.
"""

from __future__ import annotations

import os
import sys


def _ref_threads_from_argv(argv) -> str:
    for i, a in enumerate(argv):
        if a == "--ref-threads" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--ref-threads="):
            return a.split("=", 1)[1]
    return "1"


# BLAS threads of the NumPy reference, set before NumPy loads. Default 1: the reference
# works on 70 x 70 matrices, where OpenBLAS threads only add overhead, and on a loaded
# machine they make it up to 30x slower (measured here), which would inflate the speed-ups.
_REF_THREADS = _ref_threads_from_argv(sys.argv)
if _REF_THREADS != "0":
    for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_v, _REF_THREADS)

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import vicjax  # noqa: F401  (XLA flags before jax starts)

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from vicjax.dynamics import (
    buffer_add,
    buffer_init,
    dynamics_prior_init,
    fit_dynamics_core,
    update_prior_core,
)

EM_ITERS = 20

# One jitted function of each kind for all sizes (a new jax.jit per size would recompile
# identical shapes: N = 4 and N = 20 share the buffer M = 20).
_FRESH = jax.jit(lambda p, b, k: update_prior_core(p, b, k, max_iters=EM_ITERS, tol=0.0))
_WARM = jax.jit(lambda p, b, k: update_prior_core(p, b, k))
_FIT = jax.jit(fit_dynamics_core)

# ----------------------------------------------------------- NumPy reference (gps code)


def _logsum(vec, axis=0, keepdims=True):
    maxv = np.max(vec, axis=axis, keepdims=keepdims)
    maxv[maxv == -float("inf")] = 0
    return np.log(np.sum(np.exp(vec - maxv), axis=axis, keepdims=keepdims)) + maxv


class RefGMM:
    """Transcription of ``gps/utility/gmm.py`` (EM part and inference)."""

    def __init__(self, mu, sigma, logmass, n):
        self.mu, self.sigma, self.logmass, self.N = mu, sigma, logmass.reshape(-1, 1), n

    def estep(self, data):
        n, d = data.shape
        k = self.sigma.shape[0]
        logobs = -0.5 * np.ones((n, k)) * d * np.log(2 * np.pi)
        for i in range(k):
            L = scipy.linalg.cholesky(self.sigma[i], lower=True)
            logobs[:, i] -= np.sum(np.log(np.diag(L)))
            soln = scipy.linalg.solve_triangular(L, (data - self.mu[i]).T, lower=True)
            logobs[:, i] -= 0.5 * np.sum(soln**2, axis=0)
        return logobs + self.logmass.T

    def inference(self, pts):
        logobs = self.estep(pts)
        logwts = logobs - _logsum(logobs, axis=1)
        logwts = (_logsum(logwts, axis=0) - np.log(pts.shape[0])).T
        wts = np.exp(logwts)
        mu = np.sum(self.mu * wts, axis=0)
        diff = self.mu - mu[None]
        sigma = np.sum((self.sigma + diff[:, None, :] * diff[:, :, None]) * wts[:, :, None], axis=0)
        m = self.N
        n0 = m - 2 - mu.shape[0]
        return mu, sigma, float(m) / self.N, float(n0) / self.N

    def update(self, data, k, max_iterations, rng):
        n, do = data.shape
        self.sigma = np.zeros((k, do, do))
        self.mu = np.zeros((k, do))
        self.logmass = np.log(1.0 / k) * np.ones((k, 1))
        self.N = n
        cidx = rng.integers(0, k, size=(1, n))
        for i in range(k):
            idx = (cidx == i)[0]
            mu = np.mean(data[idx], axis=0)
            diff = (data[idx] - mu).T
            self.mu[i] = mu
            self.sigma[i] = (1.0 / k) * diff.dot(diff.T) + np.eye(do) * 2e-6
        for _ in range(max_iterations):  # fixed count (the tolerance test is omitted)
            logobs = self.estep(data)
            logw = logobs - _logsum(logobs, axis=1)
            logwn = logw - _logsum(logw, axis=0)
            w = np.exp(logwn)
            self.logmass = _logsum(logw, axis=0).T
            self.logmass = self.logmass - _logsum(self.logmass, axis=0)
            mass = np.exp(self.logmass)
            w[:, (mass < (1.0 / k) * 1e-4)[:, 0]] = 1.0 / n
            self.mu = np.sum(w[:, :, None] * data[:, None, :], axis=0)
            wdata = data[:, None, :] * np.sqrt(w[:, :, None])
            for i in range(k):
                xx = wdata[:, i, :].T.dot(wdata[:, i, :])
                s = xx - np.outer(self.mu[i], self.mu[i])
                self.sigma[i] = 0.5 * (s + s.T) + 1e-6 * np.eye(do)


def ref_gauss_fit_joint_prior(pts, mu0, Phi, m, n0, dwts, dX, dU, sig_reg):
    D = np.diag(dwts)
    mun = np.sum((pts.T * dwts).T, axis=0)
    diff = pts - mun
    empsig = diff.T.dot(D).dot(diff)
    empsig = 0.5 * (empsig + empsig.T)
    N = dwts.shape[0]
    sigma = (N * empsig + Phi + (N * m) / (N + m) * np.outer(mun - mu0, mun - mu0)) / (N + n0)
    sigma = 0.5 * (sigma + sigma.T)
    sigma += sig_reg
    fd = np.linalg.solve(sigma[:dX, :dX], sigma[:dX, dX : dX + dU]).T
    fc = mun[dX : dX + dU] - fd.dot(mun[:dX])
    dynsig = sigma[dX : dX + dU, dX : dX + dU] - fd.dot(sigma[:dX, :dX]).dot(fd.T)
    return fd, fc, 0.5 * (dynsig + dynsig.T)


def ref_fit(X, U, gmm: RefGMM, strength=1.0, regularization=1e-6, literal=True):
    """``DynamicsLRPrior.fit`` with ``DynamicsPriorGMM.eval``.

    ``literal=True`` keeps the reference's ``sig_reg[it, it] = regularization``, which (NumPy
    slice assignment) sets *every entry* of the ``[x, u]`` block to 1e-6: a rank-one term,
    not a ridge. vicjax adds the ridge on the diagonal (what a regularisation of the
    covariance means); ``literal=False`` does that, for the agreement check.
    """
    N, T, dX = X.shape
    dU = U.shape[2]
    Fm = np.zeros([T, dX, dX + dU])
    fv = np.zeros([T, dX])
    dyn_covar = np.zeros([T, dX, dX])
    it = slice(dX + dU)
    dwts = (1.0 / N) * np.ones(N)
    for t in range(T - 1):
        Ys = np.c_[X[:, t, :], U[:, t, :], X[:, t + 1, :]]
        mu0, Phi, mm, n0 = gmm.inference(Ys)
        n0, mm = n0 * strength, mm * strength
        Phi = Phi * mm
        sig_reg = np.zeros((dX + dU + dX, dX + dU + dX))
        if literal:
            sig_reg[it, it] = regularization
        else:
            sig_reg[it, it] = regularization * np.eye(dX + dU)
        Fm[t], fv[t], dyn_covar[t] = ref_gauss_fit_joint_prior(Ys, mu0, Phi, mm, n0, dwts, dX + dU, dX, sig_reg)
    return Fm, fv, dyn_covar


# ------------------------------------------------------------------------ data


def lg_rollouts(rng, n, T, dX, dU):
    """Rollouts of a random stable time-varying linear-Gaussian system."""
    a = np.eye(dX) * 0.9 + 0.05 * rng.standard_normal((dX, dX)) / np.sqrt(dX)
    b = 0.3 * rng.standard_normal((dX, dU)) / np.sqrt(dU)
    x = np.zeros((n, T, dX))
    u = rng.standard_normal((n, T, dU))
    x[:, 0] = 0.1 * rng.standard_normal((n, dX))
    for t in range(T - 1):
        s = 1.0 + 0.05 * np.sin(t / 10)
        x[:, t + 1] = x[:, t] @ (s * a).T + u[:, t] @ b.T + 0.02 * rng.standard_normal((n, dX))
    return x, u


def best_time(f, reps, min_time=0.2):
    """``(wall, cpu)``: minimum wall and process-CPU time (s) over ``reps`` blocked calls
    (at least ``min_time`` in all).

    The minimum, not the median: on a shared CPU, other processes' load inflates some
    calls by 10-100x (XLA:CPU's thread pool waits for time slices); the minimum is the
    figure least affected, for JAX and the NumPy reference alike. The CPU time (all
    threads of this process) excludes the time spent waiting for a core, so on a loaded
    machine it is the steadier measure of the work each side does.
    """
    walls, cpus = [], []
    start = time.perf_counter()
    while len(walls) < reps or (time.perf_counter() - start < min_time and len(walls) < 50):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(f())
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return min(walls), min(cpus)


def _min2(a, b):
    return min(a[0], b[0]), min(a[1], b[1])


def bench_one(N, T, dX, dU, reps, ref_reps, key):
    rng = np.random.default_rng(N)
    M = max(20, N)
    bx, bu = lg_rollouts(rng, M, T, dX, dU)
    x, u = lg_rollouts(rng, N, T, dX, dU)
    buf = buffer_add(buffer_init(M, T, dX, dU), bx.astype(np.float32), bu.astype(np.float32))
    prior0 = dynamics_prior_init(buf)
    K = prior0.gmm.means.shape[0]
    fresh, warm, fit = _FRESH, _WARM, _FIT  # shared: N = 4 and 20 (same buffer shapes) compile the refits once
    xj, uj = jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32)
    wall0 = time.perf_counter()

    t0 = time.perf_counter()
    fresh_c = fresh.lower(prior0, buf, key).compile()  # a cache hit when N = 20 follows N = 4
    c_fresh = time.perf_counter() - t0
    prior = warm(prior0, buf, key)  # a converged prior (also compiles `warm`)
    t0 = time.perf_counter()
    fit_c = fit.lower(xj, uj, prior).compile()
    c_fit = time.perf_counter() - t0

    # Reference: GMM with the same parameters (float64) for the fit; its own EM for the refit.
    g = prior.gmm
    lw = np.asarray(g.log_weights, np.float64)
    ref_gmm = RefGMM(np.asarray(g.means, np.float64), np.asarray(g.covs, np.float64), lw, float(g.n_points))
    pts = np.concatenate([bx[:, :-1], bu[:, :-1], bx[:, 1:]], axis=-1).reshape(M * (T - 1), -1)
    em = RefGMM(None, None, np.zeros(K), 0)
    em_reps = 1 if M > 20 else ref_reps

    # Interleaved rounds (JAX, then the reference), minimum of each: bursts of load from
    # other processes hit both sides alike.
    inf = (float("inf"), float("inf"))
    t_fit = t_ref_fit = t_fresh = t_ref_em = t_warm = inf
    for r in range(ref_reps):
        t_fit = _min2(t_fit, best_time(lambda: fit_c(xj, uj, prior), max(1, reps // ref_reps), 0.05))
        t_ref_fit = _min2(t_ref_fit, best_time(lambda: ref_fit(x, u, ref_gmm), 1, 0.0))
        t_fresh = _min2(t_fresh, best_time(lambda: fresh_c(prior0, buf, key), 1, 0.0))
        t_warm = _min2(t_warm, best_time(lambda: warm(prior, buf, key), 1, 0.0))
        if r < em_reps:
            t_ref_em = _min2(t_ref_em, best_time(lambda: em.update(pts, K, EM_ITERS, np.random.default_rng(0)), 1, 0.0))
    warm_iters = int(warm(prior, buf, key).em_iters)

    # Sanity: the JAX fit agrees with the reference fit on the same GMM (float32 vs float64).
    Fm_lit = ref_fit(x, u, ref_gmm)[0]
    Fm_ref = ref_fit(x, u, ref_gmm, literal=False)[0]
    Fm = np.asarray(fit_c(xj, uj, prior).Fm, np.float64)
    fm_err = float(np.max(np.abs(Fm[:-1] - Fm_ref[:-1])) / np.max(np.abs(Fm_ref[:-1])))
    with jax.enable_x64(True):  # the same fit in float64: agrees with the reference to rounding
        p64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a, prior)
        # Re-factor the covariances in float64, as the reference does on every evaluation.
        p64 = p64._replace(gmm=p64.gmm._replace(chols=jnp.linalg.cholesky(p64.gmm.covs)))
        Fm64 = np.asarray(_FIT(jnp.asarray(x), jnp.asarray(u), p64).Fm)
    fm_err64 = float(np.max(np.abs(Fm64[:-1] - Fm_ref[:-1])) / np.max(np.abs(Fm_ref[:-1])))
    fm_lit = float(np.max(np.abs(Fm64[:-1] - Fm_lit[:-1])) / np.max(np.abs(Fm_lit[:-1])))
    return {
        "N": N, "T": T, "dX": dX, "dU": dU, "M": M, "K": int(K), "D": 2 * dX + dU, "points": M * (T - 1),
        "fit_jax_s": t_fit[0], "fit_ref_s": t_ref_fit[0], "fit_speedup": t_ref_fit[0] / t_fit[0],
        "refit_jax_s": t_fresh[0], "refit_ref_s": t_ref_em[0], "refit_speedup": t_ref_em[0] / t_fresh[0],
        "fit_jax_cpu_s": t_fit[1], "fit_ref_cpu_s": t_ref_fit[1], "fit_cpu_speedup": t_ref_fit[1] / t_fit[1],
        "refit_jax_cpu_s": t_fresh[1], "refit_ref_cpu_s": t_ref_em[1], "refit_cpu_speedup": t_ref_em[1] / t_fresh[1],
        "em_iters": EM_ITERS, "warm_refit_jax_s": t_warm[0], "warm_refit_jax_cpu_s": t_warm[1], "warm_refit_iters": warm_iters,
        "compile_fit_s": c_fit, "compile_refit_s": c_fresh, "fit_rel_diff_vs_ref": fm_err, "fit_rel_diff_vs_ref_float64": fm_err64,
        "fit_rel_diff_float64_vs_literal_ref_reg": fm_lit, "wall_s": time.perf_counter() - wall0,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="T=20, N=4, 20")
    ap.add_argument("--out", type=str, default=None, help="write all figures to this JSON file")
    ap.add_argument("--T", type=int, default=None)
    ap.add_argument("--ref-threads", type=str, default="1", help="BLAS threads for the NumPy reference (0: BLAS default)")
    args = ap.parse_args()
    T = args.T or (20 if args.quick else 100)
    Ns = [4, 20] if args.quick else [4, 20, 100]
    dX, dU = 32, 6
    reps, ref_reps = (6, 2) if args.quick else (9, 3)
    dev = jax.devices()[0]
    key = jax.random.key(0)
    wall0 = time.perf_counter()
    rows = [bench_one(N, T, dX, dU, reps, ref_reps, key) for N in Ns]
    wall = time.perf_counter() - wall0
    device = f"{dev.platform}: {dev.device_kind}"
    print(f"\nDynamics fit with GMM prior, T={T}, dX={dX}, dU={dU}, D={2 * dX + dU}; device {device}; "
          f"JAX float32 vs NumPy reference float64 ({os.environ.get('OPENBLAS_NUM_THREADS', 'default')} BLAS "
          f"thread(s)); EM {EM_ITERS} iterations fixed\n")
    print("| N | buffer M x (T-1) pts | K | fit_dynamics JAX | reference loop | speed-up "
          "| GMM refit JAX | reference EM | speed-up | warm refit JAX (iters) | compile fit / refit |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['N']} | {r['M']} x {r['T'] - 1} = {r['points']} | {r['K']} | {r['fit_jax_s'] * 1e3:.1f} ms "
              f"| {r['fit_ref_s'] * 1e3:.0f} ms | {r['fit_speedup']:.0f}x | {r['refit_jax_s'] * 1e3:.0f} ms "
              f"| {r['refit_ref_s'] * 1e3:.0f} ms | {r['refit_speedup']:.1f}x "
              f"| {r['warm_refit_jax_s'] * 1e3:.0f} ms ({r['warm_refit_iters']}) "
              f"| {r['compile_fit_s']:.1f} s / {r['compile_refit_s']:.1f} s |")
    print(f"\nmax |Fm_jax - Fm_ref| / max |Fm_ref|: float32 {max(r['fit_rel_diff_vs_ref'] for r in rows):.1e}, "
          f"float64 {max(r['fit_rel_diff_vs_ref_float64'] for r in rows):.1e} (reference with a diagonal ridge); "
          f"float64 vs the reference's literal rank-one 'ridge': "
          f"{max(r['fit_rel_diff_float64_vs_literal_ref_reg'] for r in rows):.1e}")
    if dev.platform == "cpu":
        print("\nProcess CPU time (all threads; excludes waiting for a core on a loaded machine), best of the same calls:\n")
        print("| N | fit_dynamics JAX | reference loop | speed-up | GMM refit JAX | reference EM | speed-up |")
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['N']} | {r['fit_jax_cpu_s'] * 1e3:.1f} ms | {r['fit_ref_cpu_s'] * 1e3:.0f} ms "
                  f"| {r['fit_cpu_speedup']:.0f}x | {r['refit_jax_cpu_s'] * 1e3:.0f} ms | {r['refit_ref_cpu_s'] * 1e3:.0f} ms "
                  f"| {r['refit_cpu_speedup']:.1f}x |")
    per_n = ", ".join(f"N={r['N']}: {r['wall_s']:.0f} s" for r in rows)
    print(f"wall time {wall:.0f} s ({per_n}; compiles included)")
    if args.out:
        meta = {
            "device": device, "jax": jax.__version__, "numpy": np.__version__, "python": platform.python_version(),
            "machine": platform.machine(), "cpu_count": os.cpu_count(), "quick": args.quick,
            "ref_blas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "default"),
            "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None, "wall_s": wall,
        }
        with open(args.out, "w") as f:
            json.dump({"meta": meta, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
