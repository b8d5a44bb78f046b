"""Benchmark of the iLQG C-step (vicjax.ilqg): backward pass and eta search.

Prints markdown tables; ``--out FILE.json`` also writes every figure with the device
name and versions. Runs on whatever ``jax.devices()[0]`` is; one full-size run on a GPU
measures every backward-pass variant, batch size and eta search the automatic choices of
``vicjax.ilqg`` (``default_backward_method``, ``default_num_candidates``) rest on.

    python benchmarks/bench_ilqg.py            # full size (T=100, dX=32, dU=6 and 7)
    python benchmarks/bench_ilqg.py --quick    # small and fast
    python benchmarks/bench_ilqg.py --out ilqg.json

Measured:
1. Backward pass, one problem: the float64 NumPy reference loop (``tests/_ref_ilqg.py``,
   the reference GPS code's loop) vs each JAX variant (``method`` scan / homogeneous /
   fused / parallel / auto, ``lax.scan`` unroll), float32 and float64, each with its
   largest relative error against the float64 reference.
2. Batch scaling: ``jax.vmap`` over B independent problems: GPU B = 1, 64, 1024, 8192;
   CPU B = 1, 64 (1024 with ``--all`` or ``--batches 1 64 1024``). Ends with the
   fastest variant per batch size (the ``_ACCEL_AUTO`` table of ``vicjax._riccati``).
3. The C-step: :func:`vicjax.ilqg.update` (M candidates per round, vmapped) vs the
   reference's sequential bisection (``update_bisection`` in ``tests/_ref_ilqg.py``):
   passes, sequential rounds, wall time, and wall time over one backward pass, cold
   (eta_init = 1) and warm started.
4. (GPU, or ``--all``) the C-step vmapped over 64 problems.

``--all`` adds the slower variants. Timings: median over interleaved rounds of short hot
loops (each function called back-to-back for ~20 ms per round, ``round_robin``) after
``block_until_ready``, compilation excluded (reported separately, from
``jit(...).lower(...).compile()``). The functions are timed as users call them in a hot
loop: under ``jax.jit`` (argument validation happens at trace time only). A variant that
fails to compile or run (e.g. out of memory) is reported as failed; the run goes on.
"""

from __future__ import annotations

import os

# The NumPy baselines do small-matrix LAPACK calls; with XLA's CPU thread pool alive in
# the same process, a multi-threaded OpenBLAS thrashes (measured ~200x slower on the
# 2-core CPU). One BLAS thread is the fair baseline. Set before NumPy loads.
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import vicjax  # noqa: F401, E402  (XLA flags before jax starts)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import _ref_ilqg as R  # noqa: E402

from vicjax import ilqg  # noqa: E402
from vicjax.types import LinearGaussianDynamics, QuadraticCost  # noqa: E402


def hot_loop_samples(thunks, min_rounds, max_rounds, min_time=0.0, block_s=0.02):
    """``{name: [seconds of each call]}`` of each blocked thunk, in interleaved rounds of hot loops.

    Interleaving makes the comparison fair when the machine's load changes (a shared
    CPU). Within a round each thunk runs a block of back-to-back calls lasting about
    ``block_s`` (at least one), as a hot loop calls it: calling the thunks strictly in
    turn, one call each, makes every JAX program 1.3-1.5x slower after each NumPy call
    (cold caches and XLA threads; measured on a 2-core CPU). Rounds run until
    ``min_rounds`` are done and either ``min_time`` per thunk has passed or
    ``max_rounds`` are done.
    """
    reps_per_block = {}
    for k, f in thunks.items():
        f()
        t0 = time.perf_counter()
        f()
        reps_per_block[k] = max(1, int(block_s / max(time.perf_counter() - t0, 1e-9)))
    times = {k: [] for k in thunks}
    start = time.perf_counter()
    rounds = 0
    while rounds < min_rounds or (time.perf_counter() - start < min_time * len(thunks) and rounds < max_rounds):
        for k, f in thunks.items():
            for _ in range(reps_per_block[k]):
                t0 = time.perf_counter()
                f()
                times[k].append(time.perf_counter() - t0)
        rounds += 1
    return times


def round_robin(thunks, min_time=0.3, min_reps=3, max_reps=200):
    """Median seconds of each blocked thunk over :func:`hot_loop_samples`' rounds."""
    times = hot_loop_samples(thunks, min_reps, max_reps, min_time)
    return {k: statistics.median(v) for k, v in times.items()}


def compiled(fn, *args, static=()):
    """``(compiled_fn, compile_seconds)``."""
    t0 = time.perf_counter()
    c = jax.jit(fn, static_argnames=static).lower(*args).compile()
    return c, time.perf_counter() - t0


def problem(T, dX, dU, seed=0):
    return R.random_problem(np.random.default_rng(seed), T, dX, dU)


def to_jax(p, dtype):
    c = {k: jnp.asarray(np.asarray(v, dtype)) for k, v in p.items()}
    dyn = LinearGaussianDynamics(c["Fm"], c["fv"], c["W"], c["x0_mean"], c["x0_cov"])
    cost = QuadraticCost(c["Cm"], c["cv"])
    ref = ilqg.make_policy(c["rK"], c["rk"], c["rcov"])
    return dyn, cost, ref


def batch_of(tree, B, key):
    """B copies of one problem on the device, with distinct cost vectors and ref offsets."""
    dyn, cost, ref = tree
    k1, k2 = jax.random.split(key)
    tile = lambda x: jnp.broadcast_to(x, (B,) + x.shape) + jnp.zeros((B,) + x.shape, x.dtype)  # noqa: E731
    dyn_b = jax.tree.map(tile, dyn)
    cost_b = jax.tree.map(tile, cost)
    cost_b = cost_b._replace(cv=cost_b.cv + 0.1 * jax.random.normal(k1, cost_b.cv.shape, cost_b.cv.dtype))
    ref_b = jax.tree.map(tile, ref)
    ref_b = ref_b._replace(k=ref_b.k + 0.1 * jax.random.normal(k2, ref_b.k.shape, ref_b.k.dtype))
    return dyn_b, cost_b, ref_b


def numpy_lean_backward(Fm, fv, fCm, fcv, dX):
    """A lean NumPy loop of the same recursion (one solve per step), a fairer baseline."""
    T = Fm.shape[0]
    dU = fCm.shape[-1] - dX
    Vxx = np.zeros((dX, dX))
    Vx = np.zeros(dX)
    out = []
    rhs_eye = np.eye(dU)
    for t in range(T - 1, -1, -1):
        F = Fm[t]
        Qtt = fCm[t] + F.T @ Vxx @ F
        Qt = fcv[t] + F.T @ (Vx + Vxx @ fv[t])
        Qtt = 0.5 * (Qtt + Qtt.T)
        Quu, Qux, Qu = Qtt[dX:, dX:], Qtt[dX:, :dX], Qt[dX:]
        np.linalg.cholesky(Quu)  # PD check
        X = np.linalg.solve(Quu, np.concatenate([rhs_eye, Qux, Qu[:, None]], axis=1))
        cov, K, k = X[:, :dU], -X[:, dU:-1], -X[:, -1]
        chol = np.linalg.cholesky(cov)
        Vxx = Qtt[:dX, :dX] + Qtt[:dX, dX:] @ K
        Vxx = 0.5 * (Vxx + Vxx.T)
        Vx = Qt[:dX] + Qtt[:dX, dX:] @ k
        out.append((K, k, cov, chol))
    return out


def variants(dtype, everything, quick, on_gpu, dU=6):
    """(label, method, unroll) triples timed for the single-problem table.

    Trimmed so that a full GPU run (about 40 compiles) stays within a few minutes;
    ``--all`` adds homogeneous, more unroll factors and float64 scan.
    """
    base = [("fused", "fused", 1), ("parallel", "parallel", 1)]
    if on_gpu and dtype == np.float32:
        base.append(("kernel", "kernel", 1))
    if quick:
        return [("scan", "scan", 1)] + base
    if everything:
        out = [("scan", "scan", 1), ("homogeneous", "homogeneous", 1)] + base + [
            ("fused", "fused", 4), ("fused", "fused", 10), ("fused", "fused", 100), ("scan", "scan", 10),
            ("auto", "auto", None)]
        return out if (dtype == np.float32 and dU == 6) else [("scan", "scan", 1)] + base
    if dtype == np.float64 or dU != 6:
        return base if on_gpu else [("scan", "scan", 1)] + base
    out = [("scan", "scan", 1)] + base
    # on a GPU "auto" is one of the rows (JSON "auto_method"): no extra compile
    return out + ([("fused", "fused", 10)] if on_gpu else [("homogeneous", "homogeneous", 1), ("auto", "auto", None)])


# Float32 peak without tensor cores, by device kind (vendor data sheets: H100 SXM5 and
# H200 SXM, 132 SMs x 128 FP32 lanes x 2 flops x 1.98 GHz).
FP32_PEAK_FLOPS = {"NVIDIA H100 80GB HBM3": 66.9e12, "NVIDIA H200": 66.9e12}


def backward_flops(T, dX, dU):
    """Flops of one backward pass as the formulas count them: ``Fm' (Vxx Fm)`` per step (``2 dX dX dY + 2 dY dX dY``)."""
    dY = dX + dU
    return T * 2 * (dX * dX * dY + dY * dX * dY)


def backward_fn(method, unroll):
    """A jittable ``(dyn, cost, ref, eta) -> (policy, ok)`` for one variant."""
    return lambda d, c, r, e: ilqg.backward_pass(d, c, r, e, method=method, unroll=unroll)


def max_rel_err(policy, ref):
    """Largest relative error over the policy's leaves against the float64 reference dict."""
    errs = []
    for f in ("K", "k", "cov", "chol", "inv_cov"):
        a = np.asarray(getattr(policy, f), np.float64)
        b = ref[f]
        errs.append(float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300)))
    return max(errs)


def try_compiled(fn, *args):
    """:func:`compiled`, or ``(None, error string)`` if compiling or a first call fails."""
    try:
        f, t_c = compiled(fn, *args)
        jax.block_until_ready(f(*args))
        return f, t_c
    except Exception as err:  # noqa: BLE001 - e.g. out of memory at a large batch
        return None, f"{type(err).__name__}: {str(err).splitlines()[0][:120]}"


def cstep_batch(res, tree, Bc, dU, kl_step, on_gpu, min_time):
    """Table 4: the C-step vmapped over a batch of problems, reference bisection vs update."""
    tb = batch_of(tree, Bc, jax.random.key(1))
    kb = jnp.full((Bc,), kl_step, jnp.float32)
    eb = jnp.ones((Bc,), jnp.float32)
    print(f"## C-step for a batch of {Bc} problems (vmap), dU={dU}, float32, cold start\n")
    print("| search | B | max rounds | time (ms) | per problem (ms) | compile (s) |")
    print("|---|---|---|---|---|---|")
    for name, fn in (
        ("bisection (reference)", lambda d, c, r, k, e: R.update_bisection(d, c, r, k, e)),
        (f"update M={ilqg.default_num_candidates()} (default)", lambda d, c, r, k, e: ilqg.update_with_info(d, c, r, k, e)),
    ):
        f, t_c = compiled(jax.vmap(fn), *tb, kb, eb)
        _, info = f(*tb, kb, eb)
        t = round_robin({name: lambda f=f: jax.block_until_ready(f(*tb, kb, eb))},
                        min_time=min_time if on_gpu else 0.0, min_reps=2)[name]
        row = dict(search=name, B=Bc, max_rounds=int(jnp.max(info.rounds)), all_converged=bool(jnp.all(info.converged)),
                   time_s=t, compile_s=t_c)
        res.setdefault("cstep_batch", []).append(row)
        print(f"| {name} | {Bc} | {row['max_rounds']} | {t * 1e3:.2f} | {t / Bc * 1e3:.3f} | {t_c:.2f} |")
    print()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (T=20, dX=8), a few seconds")
    ap.add_argument("--out", type=Path, default=None, help="write all figures to this JSON file")
    ap.add_argument("--all", action="store_true", help="also the slower variants (more unroll factors, M=8)")
    ap.add_argument("--batches", type=int, nargs="*", default=None, help="batch sizes (default: CPU 1 64, GPU 1 64 1024 8192)")
    ap.add_argument("--sections", default="single,batch,cstep,cstep_batch",
                    help="comma-separated subset of single,batch,cstep,cstep_batch (default: all; "
                         "cstep_batch runs on GPUs or with --all)")
    args = ap.parse_args(argv)
    sections = set(args.sections.split(","))

    dev = jax.devices()[0]
    on_gpu = dev.platform == "gpu"
    T, dX = (20, 8) if args.quick else (100, 32)
    dUs = (6,) if args.quick else (6, 7)
    if args.batches is not None:
        batches = args.batches
    elif args.quick:
        batches = [1, 16]
    else:
        # B=1024 on the CPU is opt-in (--batches 1 64 1024 or --all): it takes seconds per
        # variant there.
        batches = [1, 64, 1024, 8192] if on_gpu else ([1, 64, 1024] if args.all else [1, 64])
    min_time = 0.1 if args.quick else 0.3
    res = {
        "device": str(dev.device_kind),
        "platform": dev.platform,
        "jax": jax.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "T": T,
        "dX": dX,
        "quick": args.quick,
        "auto_method": {dU: ilqg.default_backward_method(dU) for dU in dUs},
        "auto_method_batched": {B: ilqg.default_backward_method(6, batched=True, batch_size=B) for B in (1, 64, 1024, 8192)},
        "single": [],
        "batch": [],
        "cstep": [],
    }
    print(f"# iLQG benchmark: {dev.device_kind} ({dev.platform}), JAX {jax.__version__}, T={T}, dX={dX}\n")
    t_start = time.perf_counter()

    def checkpoint(section):
        """Elapsed time so far; the JSON is rewritten after every section (a run cut off
        by a time limit keeps what it measured)."""
        res.setdefault("elapsed_s", {})[section] = time.perf_counter() - t_start
        print(f"[{section} done at {res['elapsed_s'][section]:.0f} s]\n")
        if args.out is not None:
            args.out.write_text(json.dumps(res, indent=2))


    # 1. single problem ------------------------------------------------------------
    best_single = {}
    if "single" in sections:
        single_section(res, args, T, dX, dUs, on_gpu, min_time, best_single)
        checkpoint("single")
    dU = dUs[0]
    p = problem(T, dX, dU)
    tree = to_jax(p, np.float32)
    if "batch" in sections:
        batch_section(res, args, tree, dU, batches, on_gpu, min_time)
        checkpoint("batch")
    if "cstep" in sections:
        cstep_section(res, args, tree, T, dU, on_gpu, min_time, best_single)
        checkpoint("cstep")
    # 4. batched C-step (GPU or --all: on the CPU its compile alone takes ~10 s) ----
    Bc = 8 if args.quick else 64
    if not (on_gpu or args.all) or "cstep_batch" not in sections:
        Bc = 0
    if Bc:
        cstep_batch(res, tree, Bc, dU, 0.2 * T, on_gpu, min_time)
    print()
    print(f"auto backward method here: {res['auto_method']}; update's default candidates per round: "
          f"{ilqg.default_num_candidates()}")
    checkpoint("total")
    if args.out is not None:
        print(f"wrote {args.out}")
    return res


def single_section(res, args, T, dX, dUs, on_gpu, min_time, best_single):
    """Table 1: one problem, every variant, vs the NumPy loops (fills ``best_single``)."""
    print("## Backward pass, one problem\n")
    print("| dU | implementation | dtype | time (ms) | speed-up vs NumPy | max rel. err vs f64 ref | compile (s) |")
    print("|---|---|---|---|---|---|---|")
    for dU in dUs:
        p = problem(T, dX, dU)
        rchol = np.stack([np.linalg.cholesky(S) for S in p["rcov"]])
        ref_args = (p["Fm"], p["fv"], p["Cm"], p["cv"], p["rK"], p["rk"], rchol, 1.0)
        fCm, fcv = R.compute_costs(p["Cm"], p["cv"], p["rK"], p["rk"], rchol, 1.0)
        ref_sol = R.backward(*ref_args)
        thunks = {
            ("NumPy reference loop (GPS-style, scipy)", "float64"): lambda: R.backward(*ref_args),
            ("NumPy lean loop (one solve per step)", "float64"): lambda: numpy_lean_backward(
                p["Fm"], p["fv"], fCm, fcv, dX),
        }
        compile_s, errs = {}, {}
        for dtype in (np.float32, np.float64) if (dU == 6 or not on_gpu or args.all) else (np.float32,):
            x64 = dtype == np.float64
            with jax.enable_x64(x64):
                tree = to_jax(p, dtype)
                eta = jnp.asarray(1.0, dtype)
                for label, method, unroll in variants(dtype, args.all, args.quick, on_gpu, dU):
                    if method == "auto":
                        label = f"auto (= {ilqg.default_backward_method(dU)[0]})"
                    key = (f"jax {label} unroll={unroll if unroll is not None else 'default'}", np.dtype(dtype).name)
                    f, t_c = try_compiled(backward_fn(method, unroll), *tree, eta)
                    if f is None:
                        print(f"| {dU} | {key[0]} | {key[1]} | failed: {t_c} | | | |")
                        res["single"].append(dict(dU=dU, impl=key[0], dtype=key[1], error=t_c))
                        continue
                    compile_s[key] = t_c
                    errs[key] = max_rel_err(f(*tree, eta)[0], ref_sol)

                    def thunk(f=f, tree=tree, eta=eta, x64=x64):
                        with jax.enable_x64(x64):
                            jax.block_until_ready(f(*tree, eta))

                    thunks[key] = thunk
        times = round_robin(thunks, min_time=min_time / 2)
        t_np = times[("NumPy reference loop (GPS-style, scipy)", "float64")]
        for (name, dtn), t in times.items():
            t_c = compile_s.get((name, dtn))
            err = errs.get((name, dtn))
            res["single"].append(dict(dU=dU, impl=name, dtype=dtn, time_s=t, compile_s=t_c, max_rel_err=err))
            cs = "-" if t_c is None else f"{t_c:.2f}"
            es = "-" if err is None else f"{err:.1e}"
            print(f"| {dU} | {name} | {dtn} | {t * 1e3:.3f} | {t_np / t:.1f}x | {es} | {cs} |")
            if name.startswith("jax") and dtn == "float32":
                best_single.setdefault(dU, (t, name))
                best_single[dU] = min(best_single[dU], (t, name))
    res["best_single"] = {str(k): dict(time_s=v[0], impl=v[1]) for k, v in best_single.items()}
    print()
    for k, (t, name) in best_single.items():
        print(f"fastest one-problem backward pass, dU={k}, float32: {name}, {t * 1e3:.3f} ms")
    print()


def batch_section(res, args, tree, dU, batches, on_gpu, min_time):
    """Table 2: vmap over B problems, per variant; the fastest per batch size."""
    print(f"## Backward pass, batch of B problems (vmap), dU={dU}, float32\n")
    print("(auto: " + ", ".join(f"B={B} -> {ilqg.default_backward_method(dU, batched=True, batch_size=B)[0]}"
                                for B in batches) + ")\n")
    T, dX = tree[0].Fm.shape[0], tree[0].Fm.shape[1]
    peak = FP32_PEAK_FLOPS.get(jax.devices()[0].device_kind)
    print(f"(GFLOP/s: {backward_flops(T, dX, dU) / 1e6:.1f} MFLOP per problem, Fm' (Vxx Fm) per step; "
          f"% of peak: of the card's float32 peak without tensor cores, {peak / 1e12 if peak else float('nan'):.1f} TFLOP/s)\n")
    print("| implementation | B | time (ms) | per problem (us) | GFLOP/s | % of fp32 peak | compile (s) |")
    print("|---|---|---|---|---|---|---|")
    if on_gpu and not args.all:  # scan / homogeneous batches come with --all
        # "auto" is the parallel row at B=1 and a fused row above (_ACCEL_AUTO)
        batch_variants = [("fused", "fused", 1), ("fused", "fused", 4), ("parallel", "parallel", 1), ("kernel", "kernel", 1)]
    else:
        batch_variants = [("scan", "scan", 1), ("fused", "fused", 1), ("parallel", "parallel", 1), ("auto", "auto", None)]
        if not on_gpu:  # one problem after another (lax.map) instead of vmap
            batch_variants.insert(2, ("fused, lax.map over the batch", "fused-map", 1))
    if args.all:
        batch_variants += [("homogeneous", "homogeneous", 1), ("fused", "fused", 4)]
    best_batch = {}
    for B in batches:
        tb = batch_of(tree, B, jax.random.key(B))
        eta = jnp.ones((B,), jnp.float32)
        thunks, compile_s, methods = {}, {}, {}
        for label, method, unroll in batch_variants:
            if method == "parallel" and B > 1024:
                continue  # ~6x the flops of the sequential pass and T-wide temporaries: not for big batches
            if method == "auto":
                label = f"auto (= {ilqg.default_backward_method(dU, batched=True, batch_size=B)[0]}"
                label += ")"
            name = f"jax {label} unroll={unroll if unroll is not None else 'default'}"
            if method == "fused-map":
                fn = lambda *a: jax.lax.map(lambda x: backward_fn("fused", 1)(*x), a)  # noqa: E731
            else:
                fn = jax.vmap(backward_fn(method, unroll))
            f, t_c = try_compiled(fn, *tb, eta)
            if f is None:
                print(f"| {name} | {B} | failed: {t_c} | | | | |")
                res["batch"].append(dict(dU=dU, impl=name, B=B, error=t_c))
                continue
            compile_s[name] = t_c
            methods[name] = method
            thunks[name] = lambda f=f, tb=tb, eta=eta: jax.block_until_ready(f(*tb, eta))
        slow = not on_gpu and B >= 512
        times = round_robin(thunks, min_time=0.0 if slow else min_time / 2, min_reps=1 if slow else 2)
        for name, t in times.items():
            gflops = backward_flops(T, dX, dU) * B / t / 1e9
            frac = gflops * 1e9 / peak if peak else None
            res["batch"].append(dict(dU=dU, impl=name, B=B, time_s=t, compile_s=compile_s[name], gflops=gflops,
                                     fp32_peak_fraction=frac))
            fs = "-" if frac is None else f"{100 * frac:.1f}"
            print(f"| {name} | {B} | {t * 1e3:.3f} | {t / B * 1e6:.1f} | {gflops:.0f} | {fs} | {compile_s[name]:.2f} |")
            if "auto" not in name:
                best_batch[B] = min(best_batch.get(B, (np.inf, "", "")), (t, name, methods[name]))
        del tb, thunks
    print()
    res["best_batch"] = {str(B): dict(time_s=t, impl=n, method=m) for B, (t, n, m) in best_batch.items()}
    for B, (t, n, m) in best_batch.items():
        print(f"fastest batched variant at B={B}: {n}, {t * 1e3:.3f} ms")
    print("auto table (largest B, method) from these measurements: "
          + ", ".join(f"({B}, {m!r})" for B, (t, n, m) in sorted(best_batch.items())))
    print()


def cstep_section(res, args, tree, T, dU, on_gpu, min_time, best_single):
    """Table 3: the C-step, update with M candidates per round vs the reference bisection."""
    kl_step = 0.2 * T  # base_kl_step 0.2, step_mult 1 (the reference's default)
    t_bw = best_single.get(dU, (np.nan, ""))[0]
    print(f"## C-step (eta search), dU={dU}, float32, kl_step = 0.2 T = {kl_step:g}, tolerance 10%\n")
    print(f"(x one pass: wall time over the fastest one-problem backward pass above, {t_bw * 1e3:.3f} ms)\n")
    print("| search | start | passes | sequential rounds | KL / target | time (ms) | x one pass | compile (s) |")
    print("|---|---|---|---|---|---|---|---|")
    M_def = ilqg.default_num_candidates()
    if args.all:
        Ms = [(1, "auto"), (4, "auto"), (8, "auto"), (32, "auto"), (32, "fused"), (128, "auto")]
    elif args.quick:
        Ms = [(M_def, "auto")]
    else:
        Ms = [(1, "auto"), (32, "auto"), (32, "fused"), (128, "auto")] if on_gpu else [(1, "auto"), (4, "auto")]
    searches = [("bisection (reference)", None, None)] + [
        (f"update M={m}{'' if meth == 'auto' else ' ' + meth}{' (default)' if m == M_def and meth == 'auto' else ''}", m, meth)
        for m, meth in Ms
    ]
    d, c, r = tree
    kls = jnp.asarray(kl_step, jnp.float32)
    eta_star = float(R.update_bisection(d, c, r, kls, 1.0)[1].eta)
    rows = []
    fns = {}
    for name, M, meth in searches:
        if M is None:
            fn = lambda d, c, r, k, e: R.update_bisection(d, c, r, k, e)  # noqa: E731
        else:
            fn = lambda d, c, r, k, e, M=M, meth=meth: ilqg.update_with_info(  # noqa: E731
                d, c, r, k, e, num_candidates=M, method=meth)
        f, t_c = try_compiled(fn, d, c, r, kls, jnp.asarray(1.0, jnp.float32))
        if f is None:
            print(f"| {name} | - | failed: {t_c} | | | | | |")
            res["cstep"].append(dict(search=name, error=t_c))
            continue
        fns[name] = (f, t_c)
    for start, e0 in (("cold (eta_init=1)", 1.0), ("warm (eta_init=2 eta*)", 2.0 * eta_star)):
        e0 = jnp.asarray(e0, jnp.float32)
        thunks = {name: (lambda f=f: jax.block_until_ready(f(d, c, r, kls, e0))) for name, (f, _) in fns.items()}
        times = round_robin(thunks, min_time=min_time / 2, min_reps=2)
        for name, (f, t_c) in fns.items():
            _, info = f(d, c, r, kls, e0)
            rows.append(dict(search=name, start=start, passes=int(info.passes), rounds=int(info.rounds),
                             kl=float(info.kl), kl_step=kl_step, eta=float(info.eta),
                             converged=bool(info.converged), time_s=times[name], compile_s=t_c,
                             x_one_pass=times[name] / t_bw))
    rows.sort(key=lambda r: r["start"])
    for row in rows:
        res["cstep"].append(row)
        print(f"| {row['search']} | {row['start']} | {row['passes']} | {row['rounds']} | {row['kl'] / kl_step:.3f} "
              f"| {row['time_s'] * 1e3:.2f} | {row['x_one_pass']:.2f} | {row['compile_s']:.2f} |")
    print()


if __name__ == "__main__":
    main()
