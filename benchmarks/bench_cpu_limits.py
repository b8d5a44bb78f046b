"""What this CPU can do at all: the floors under a 20x speed-up of the CPU numerics.

Prints markdown tables; ``--out FILE.json`` writes every figure with the machine.

    python benchmarks/bench_cpu_limits.py            # full size (about a minute)
    python benchmarks/bench_cpu_limits.py --quick    # fewer repetitions

Measured in one process, in alternating hot loops where compared (``interleaved``):

1. **Float32 GEMM throughput**, per core and on all cores: a large GEMM under XLA (``jnp.dot``,
   ``[2048, 2048] @ [2048, 2048]``), the same in NumPy's BLAS with one thread, and the
   E-step block GEMM of ``vicjax.gmm`` (``[370, 70] @ [70, 1400]``) under XLA.
2. **Backward pass** (CPU, T = 100, dX = 32, dU = 6 and 7; 20x the float64 NumPy
   reference loop would be about 0.55 ms against an 11 ms loop): the float64
   reference loop (``tests/_ref_ilqg.py``), vicjax's ``backward_pass`` (``auto``), the
   pure-JAX floor of its formulation (a 100-step ``lax.scan`` doing only the two
   per-step products ``F' (V F)`` of the fused recursion), and the same products in
   hand-vectorised AVX2 C (``benchmarks/riccati_dots.c``, compiled here with ``cc``;
   skipped where there is no compiler or no AVX2), with and without using Q's symmetry.
3. **Dynamics fit and GMM refit** (against 20x the float64 NumPy reference):
   the reference's per-EM-iteration time and fit time (the transcriptions in
   ``bench_dynamics.py``), the fewest float32 flops any implementation must do for the
   same result (the E-step as triangular solves, ``D^2`` flops per point and cluster;
   the M-step scatter as a symmetric rank update, ``D^2`` flops per point and cluster),
   and the throughput that 20x would need, against item 1's measured peak.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one BLAS thread, as the reference baselines use

import argparse  # noqa: E402
import ctypes  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import vicjax  # noqa: F401, E402  (XLA flags before jax starts)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
sys.path.insert(0, str(HERE))
import _ref_ilqg as R  # noqa: E402
import bench_dynamics as BD  # noqa: E402
from bench_ilqg import hot_loop_samples, problem, to_jax  # noqa: E402

from vicjax import ilqg  # noqa: E402
from vicjax.dynamics import buffer_add, buffer_init, dynamics_prior_init, update_prior_core  # noqa: E402


def interleaved(thunks, rounds):
    """``{name: (min, median)}`` seconds of each blocked thunk over ``rounds`` rounds of
    alternating hot loops (:func:`bench_ilqg.hot_loop_samples`)."""
    times = hot_loop_samples(thunks, rounds, rounds)
    return {k: (min(v), statistics.median(v)) for k, v in times.items()}


# ------------------------------------------------------------------ 1. peak throughput


def peak_section(rounds):
    """Float32 GEMM throughput: per core (flops / process CPU time) and in all (flops / wall)."""
    n = 2048
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n)).astype(np.float32)
    b = rng.standard_normal((n, n)).astype(np.float32)
    aj, bj = jnp.asarray(a), jnp.asarray(b)
    dot = jax.jit(lambda x, y: x @ y)
    yb = jnp.asarray(rng.standard_normal((370, 70)).astype(np.float32))
    wb = jnp.asarray(rng.standard_normal((70, 1400)).astype(np.float32))
    # 27 blocks of the all-clusters E-step GEMM layout at 9 900 points
    estep = jax.jit(lambda y, w: jax.lax.map(lambda i: jnp.sum((y + i) @ w), jnp.arange(27.0, dtype=jnp.float32)))
    cases = {
        "xla_gemm_2048": (lambda: dot(aj, bj).block_until_ready(), 2.0 * n**3),
        "numpy_gemm_2048_1thread": (lambda: a @ b, 2.0 * n**3),
        "xla_estep_blocks": (lambda: estep(yb, wb).block_until_ready(), 27 * 2.0 * 370 * 70 * 1400),
    }
    out = {}
    for name, (f, flops) in cases.items():
        f()
        best_wall = best_cpu = float("inf")
        for _ in range(rounds):
            t0, c0 = time.perf_counter(), time.process_time()
            f()
            best_wall = min(best_wall, time.perf_counter() - t0)
            best_cpu = min(best_cpu, time.process_time() - c0)
        out[name + "_gflops_wall"] = flops / best_wall / 1e9
        out[name + "_gflops_per_core"] = flops / best_cpu / 1e9
        out[name + "_threads"] = best_cpu / best_wall
    return out


# ------------------------------------------------------------------ 2. backward pass


def build_native():
    """``(ctypes function, None)`` or ``(None, reason)``."""
    if platform.machine() not in ("x86_64", "AMD64"):
        return None, f"not x86-64 ({platform.machine()})"
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None, "no C compiler (cc) on PATH"
    out = Path(tempfile.mkdtemp(prefix="vicjax_dots_")) / "riccati_dots.so"
    cmd = [cc, "-O3", "-mavx2", "-mfma", "-shared", "-fPIC", str(HERE / "riccati_dots.c"), "-o", str(out)]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as e:
        return None, f"compiler {cc} did not run: {e}"
    if res.returncode != 0:
        shutil.rmtree(out.parent, ignore_errors=True)
        return None, f"compile failed: {res.stderr.strip()[:200]}"
    fn = ctypes.CDLL(str(out)).riccati_dots
    shutil.rmtree(out.parent, ignore_errors=True)  # loaded: the mapping outlives the file
    fn.argtypes = [ctypes.c_int] * 3 + [ctypes.c_void_p] * 3 + [ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn, None


def dots_floor_jax(F, V0):
    """The fused recursion's two per-step products alone (the pure-JAX floor)."""
    n = V0.shape[0]

    def body(V, Ft):
        Q = jnp.matmul(Ft.T, jnp.matmul(V, Ft, precision="highest"), precision="highest")
        s = 1.0 / (1.0 + jnp.abs(Q[0, 0]))
        return Q[:n, :n] * s, None

    return jax.lax.scan(body, V0, F, reverse=True)[0]


def ilqg_section(rounds, native, native_reason):
    rows = []
    floor = jax.jit(dots_floor_jax)
    for dU in (6, 7):
        T, dX = 100, 32
        p = problem(T, dX, dU)
        tree = to_jax(p, jnp.float32)
        bp = jax.jit(lambda d, c, r: ilqg.backward_pass(d, c, r, 1.0))
        rchol = np.stack([np.linalg.cholesky(S) for S in p["rcov"]])
        ref_args = (p["Fm"], p["fv"], p["Cm"], p["cv"], p["rK"], p["rk"], rchol, 1.0)
        n, m = dX + 1, dX + 1 + dU
        rng = np.random.default_rng(dU)
        F = (0.2 * rng.standard_normal((T, n, m))).astype(np.float32)
        V0 = np.eye(n, dtype=np.float32)
        Fj, V0j = jnp.asarray(F), jnp.asarray(V0)
        thunks = {
            "numpy_reference_f64": lambda: R.backward(*ref_args),
            "backward_pass_auto_f32": lambda: bp(*tree)[0].K.block_until_ready(),
            "jax_dots_floor_f32": lambda: floor(Fj, V0j).block_until_ready(),
        }
        agree = None
        if native is not None:
            out = np.empty((n, n), np.float32)
            ptr = lambda x: x.ctypes.data_as(ctypes.c_void_p)  # noqa: E731
            thunks["c_dots_floor_f32"] = lambda: native(T, n, m, ptr(F), ptr(V0), ptr(out), 0)
            thunks["c_dots_floor_symmetric_f32"] = lambda: native(T, n, m, ptr(F), ptr(V0), ptr(out), 1)
            native(T, n, m, ptr(F), ptr(V0), ptr(out), 1)
            sym = out.copy()
            native(T, n, m, ptr(F), ptr(V0), ptr(out), 0)
            ref = np.asarray(floor(Fj, V0j))
            agree = float(max(np.abs(out - ref).max(), np.abs(sym - ref).max()) / np.abs(ref).max())
        t = interleaved(thunks, rounds)
        row = {"dU": dU, "T": T, "dX": dX, "native": native_reason or "built", "c_vs_jax_floor_rel_diff": agree}
        for k, (tmin, tmed) in t.items():
            row[k + "_min_ms"] = tmin * 1e3
            row[k + "_median_ms"] = tmed * 1e3
        # Budgets and speed-ups from the minimum: the NumPy loop's median suffers most from
        # XLA's worker threads spinning between interleaved calls.
        row["budget_20x_reference_ms"] = row["numpy_reference_f64_min_ms"] / 20
        row["speedup_min"] = row["numpy_reference_f64_min_ms"] / row["backward_pass_auto_f32_min_ms"]
        rows.append(row)
    return rows


# ------------------------------------------------------------------ 3. dynamics fit


def dynamics_section(per_core, all_cores, quick):
    rows = []
    T, dX, dU = 100, 32, 6
    D = 2 * dX + dU
    key = jax.random.key(0)
    for N in (4, 100):
        M = max(20, N)
        rng = np.random.default_rng(N)
        bx, bu = BD.lg_rollouts(rng, M, T, dX, dU)
        x, u = BD.lg_rollouts(rng, N, T, dX, dU)
        buf = buffer_add(buffer_init(M, T, dX, dU), bx.astype(np.float32), bu.astype(np.float32))
        prior0 = dynamics_prior_init(buf)
        K = int(prior0.gmm.means.shape[0])
        pts = np.concatenate([bx[:, :-1], bu[:, :-1], bx[:, 1:]], axis=-1).reshape(M * (T - 1), -1)
        P = pts.shape[0]
        # Reference: seconds per EM iteration (5 iterations minus 1, so the seeding cancels).
        em = BD.RefGMM(None, None, np.zeros(K), 0)

        def ref_em(iters):
            t0 = time.perf_counter()
            em.update(pts, K, iters, np.random.default_rng(0))
            return time.perf_counter() - t0

        # (best of interleaved calls of each length: the reference's time varies 1.5x
        # between calls on a shared machine)
        reps = 1 if quick else (4 if N <= 20 else 2)
        t1 = t5 = float("inf")
        for _ in range(reps):
            t1, t5 = min(t1, ref_em(1)), min(t5, ref_em(5))
        ref_iter = (t5 - t1) / 4
        # JAX: the same difference on update_prior_core with a fixed iteration count.
        f1 = jax.jit(lambda p, b, k: update_prior_core(p, b, k, max_iters=1, tol=0.0))
        f5 = jax.jit(lambda p, b, k: update_prior_core(p, b, k, max_iters=5, tol=0.0))
        t = interleaved({"1": lambda: jax.block_until_ready(f1(prior0, buf, key)),
                         "5": lambda: jax.block_until_ready(f5(prior0, buf, key))}, 3 if quick else 5)
        jax_iter = (t["5"][0] - t["1"][0]) / 4
        # The fewest flops of one EM iteration: triangular E-step + symmetric M-step scatter.
        min_flops_iter = 2.0 * D * D * P * K
        # The fit's prior evaluation (E-step at the N (T-1) query points), same count.
        prior = jax.jit(lambda p, b, k: update_prior_core(p, b, k))(prior0, buf, key)
        g = prior.gmm
        ref_gmm = BD.RefGMM(np.asarray(g.means, np.float64), np.asarray(g.covs, np.float64),
                            np.asarray(g.log_weights, np.float64), float(g.n_points))
        ref_fit = float("inf")
        for _ in range(1 if quick else 3):
            t0 = time.perf_counter()
            BD.ref_fit(x, u, ref_gmm)
            ref_fit = min(ref_fit, time.perf_counter() - t0)
        min_flops_fit_estep = 1.0 * D * D * N * (T - 1) * K
        rows.append({
            "N": N, "points": P, "K": K, "D": D,
            "ref_em_iter_ms": ref_iter * 1e3, "jax_em_iter_ms": jax_iter * 1e3,
            "em_speedup": ref_iter / jax_iter,
            "min_gflop_per_em_iter": min_flops_iter / 1e9,
            "gflops_for_20x_em": min_flops_iter / (ref_iter / 20) / 1e9,
            # vicjax's E-step and scatter are dense GEMMs (XLA has no triangular / symmetric
            # product): twice the fewest flops.
            "gflops_for_20x_em_dense": 2 * min_flops_iter / (ref_iter / 20) / 1e9,
            "ref_fit_ms": ref_fit * 1e3,
            "min_gflop_fit_estep": min_flops_fit_estep / 1e9,
            "gflops_for_20x_fit_estep_alone": min_flops_fit_estep / (ref_fit / 20) / 1e9,
            "gflops_for_20x_fit_estep_alone_dense": 2 * min_flops_fit_estep / (ref_fit / 20) / 1e9,
            "peak_gflops_per_core": per_core, "peak_gflops_all_cores": all_cores,
        })
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--out", type=Path, default=None, help="write all figures to this JSON file")
    args = ap.parse_args(argv)
    wall0 = time.perf_counter()
    dev = jax.devices()[0]
    if dev.platform != "cpu":
        print(f"note: JAX's default device is {dev.platform}; this script measures the CPU", file=sys.stderr)
    peak = peak_section(3 if args.quick else 8)
    per_core = max(v for k, v in peak.items() if k.endswith("_per_core"))
    all_cores = max(v for k, v in peak.items() if k.endswith("_wall"))
    print(f"\nFloat32 GEMM, GFlop/s per core (flops / process CPU time) and in all (flops / wall time):")
    for name, label in (("xla_gemm_2048", "XLA [2048, 2048] @ [2048, 2048]"),
                        ("numpy_gemm_2048_1thread", "NumPy BLAS, 1 thread, the same"),
                        ("xla_estep_blocks", "XLA [370, 70] @ [70, 1400] x 27 (the all-clusters E-step layout)")):
        print(f"  {label}: {peak[name + '_gflops_per_core']:.0f} per core, {peak[name + '_gflops_wall']:.0f} "
              f"in all ({peak[name + '_threads']:.1f} threads busy)")

    native, reason = build_native()
    il = ilqg_section(6 if args.quick else 30, native, reason)
    print("\nBackward pass, T=100, dX=32, one problem (ms: median of the calls in alternating hot loops, min in "
          "brackets; the 20x budget and the speed-up from the minima)\n")
    print("| dU | NumPy reference (f64) | 20x budget | backward_pass auto (f32) | speed-up "
          "| pure-JAX floor: F'(VF) only | C floor (AVX2) | C floor, symmetric Q |")
    print("|---|---|---|---|---|---|---|---|")
    for r in il:
        def c(k):
            if k + "_median_ms" not in r:
                return f"skipped ({r['native']})"
            return f"{r[k + '_median_ms']:.3f} ({r[k + '_min_ms']:.3f})"
        print(f"| {r['dU']} | {c('numpy_reference_f64')} | {r['budget_20x_reference_ms']:.3f} "
              f"| {c('backward_pass_auto_f32')} | {r['speedup_min']:.1f}x | {c('jax_dots_floor_f32')} "
              f"| {c('c_dots_floor_f32')} | {c('c_dots_floor_symmetric_f32')} |")
    if il[0]["c_vs_jax_floor_rel_diff"] is not None:
        print(f"\n(C floor vs JAX floor, max relative difference: "
              f"{max(r['c_vs_jax_floor_rel_diff'] for r in il):.1e})")

    dy = dynamics_section(per_core, all_cores, args.quick)
    print("\nDynamics fit and GMM refit: what >= 20x would need (T=100, dX=32, dU=6, D=70, float32 flops at their fewest)\n")
    print("| N | points | reference EM iteration | JAX EM iteration | speed-up | fewest GFlop / iteration "
          "| GFlop/s for 20x: fewest / dense GEMMs | reference fit | fit E-step fewest GFlop | GFlop/s for 20x, E-step alone: fewest / dense "
          "| measured peak: per core / all cores |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in dy:
        print(f"| {r['N']} | {r['points']} | {r['ref_em_iter_ms']:.1f} ms | {r['jax_em_iter_ms']:.1f} ms "
              f"| {r['em_speedup']:.1f}x | {r['min_gflop_per_em_iter']:.2f} | {r['gflops_for_20x_em']:.0f} / "
              f"{r['gflops_for_20x_em_dense']:.0f} "
              f"| {r['ref_fit_ms']:.0f} ms | {r['min_gflop_fit_estep']:.3f} "
              f"| {r['gflops_for_20x_fit_estep_alone']:.0f} / {r['gflops_for_20x_fit_estep_alone_dense']:.0f} | {r['peak_gflops_per_core']:.0f} / {r['peak_gflops_all_cores']:.0f} |")
    wall = time.perf_counter() - wall0
    print(f"\nwall time {wall:.0f} s")
    if args.out:
        res = {
            "device": f"{dev.platform}: {dev.device_kind}", "cpu": platform.processor() or platform.machine(),
            "jax": jax.__version__, "numpy": np.__version__, "python": platform.python_version(),
            "peak": peak, "ilqg": il, "dynamics": dy, "wall_s": wall,
        }
        args.out.write_text(json.dumps(res, indent=2))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
