"""Wall time of one MDGPS train step (``vicjax.mdgps.make_train``), split into its stages.

    python benchmarks/bench_train_step.py [--quick] [--env peg|linear|both] [--impls auto,jax,warp,native] [--no-stages] [--out FILE.json]

For each environment: the compile time of the whole train step (first call: trace, lower,
compile, run once) and its steady-state wall time (median of ``--reps`` calls after
``block_until_ready``), then the same iteration's stages, each jitted on its own with the
inputs of a real iteration: rollouts (``env.rollout`` of the local controllers), cost
expansion, dynamics (buffer, GMM prior refit, per-step fit), policy linearisation, C-step
(eta search, vmapped over conditions) and S-step (``sgd_steps`` Adam steps). The stages
run separately add up to about the whole step (XLA fuses across stage boundaries in the
step). Device-agnostic: runs on ``jax.devices()[0]``. ``--impls``: the ``peg`` rows' physics
backends (``make_env(..., impl=...)``; default ``auto``, the backend a user gets here), one
row each, measured one after the other in the same process. ``--quick``: T = 20 and 300 SGD
steps (a smoke test); full size is the paper's (T = 100, 4 rollouts, 3000 SGD steps).
``--no-stages`` times the whole step only (the stages' own compiles double the run's time:
on an H100 the full ``peg`` run takes more than 270 s). Each figure is printed (to stderr, flushed)
as soon as it is measured, so a run stopped by a time limit still shows what it got.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time

import vicjax  # noqa: F401  (XLA flags first)

import jax
import jax.numpy as jnp

from vicjax import dynamics as dyn_lib
from vicjax.cost import make_target_cost, quadratic_expansion
from vicjax.mdgps import MDGPSConfig, c_step, lg_policy_fn, linearise_policy, make_train, s_step, s_step_data
from vicjax.policy import make_net


def _time(fn, *args, reps=3):
    out = jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def _say(name, what, seconds):
    print(f"[{name}] {what}: {seconds:.3f} s", file=sys.stderr, flush=True)


STAGES = ("rollout_s", "cost_s", "dynamics_s", "linearise_s", "cstep_s", "sstep_s")


def bench_env(name, env, cfg, reps, stages=True):
    """Compile time, median step time and (``stages``) per-stage times of one train step, in seconds."""
    init, step = make_train(cfg, env)
    impl = getattr(env, "impl", None)
    name_env, name = name, (name if impl is None else f"{name} {impl}")
    state = init(jax.random.key(0))
    t0 = time.perf_counter()
    state1, m = jax.block_until_ready(step(state, jax.random.key(1)))
    compile_s = time.perf_counter() - t0
    _say(name, "compile (first call)", compile_s)
    step_s, _ = _time(step, state1, jax.random.key(2), reps=reps)
    _say(name, f"step (median of {reps})", step_s)
    row = {"env": name_env, "impl": impl, "T": env.T, "dX": env.dX, "dU": env.dU, "num_samples": cfg.num_samples,
           "conditions": state1.eta.shape[0], "sgd_steps": cfg.sgd_steps, "algorithm": cfg.algorithm,
           "compile_s": compile_s, "step_s": step_s, **{k: None for k in STAGES}, "cstep_passes": None}
    if not stages:
        return row

    # stages, with the inputs of iteration 1
    st = state1
    N, T, dX = cfg.num_samples, env.T, env.dX
    M = st.eta.shape[0]
    roll = jax.jit(lambda lg, k, c: jax.vmap(lambda l_, k_, c_: env.rollout(lg_policy_fn, l_, k_, N, c_))(
        lg, jax.random.split(k, M), c))
    t_roll, samples = _time(roll, st.local, jax.random.key(3), st.conditions, reps=reps)
    _say(name, "rollouts", t_roll)
    cost = make_target_cost(cfg.cost, env.point_index, dX, T)
    target = jnp.asarray(env.target_x, samples.x.dtype)
    expand = jax.jit(jax.vmap(lambda x, u: quadratic_expansion(lambda a, b, t: cost(a, b, t, target), x, u)))
    t_cost, (qcost, cc, _) = _time(expand, samples.x, samples.u, reps=reps)
    kw = dict(min_samples_per_cluster=cfg.min_samples_per_cluster, max_iters=cfg.em_iters)

    def fit(buffer, prior, x, u, key):
        buffer = jax.vmap(dyn_lib.buffer_add_core)(buffer, x, u)
        prior = jax.vmap(lambda p, b, k: dyn_lib.update_prior_core(p, b, k, **kw))(prior, buffer, jax.random.split(key, M))
        return jax.vmap(dyn_lib.fit_dynamics_core)(x, u, prior)

    t_dyn, dyn = _time(jax.jit(fit), st.buffer, st.dyn_prior, samples.x, samples.u, jax.random.key(4), reps=reps)
    if cfg.uses_network:
        net = make_net(cfg.policy, env.dU)
        lin = jax.jit(jax.vmap(lambda p, x, f: linearise_policy(net, p, x, f, cfg.constants.policy_prior_strength, cfg.constants.policy_prior),
                               in_axes=(None, 0, 0)))
        t_lin, ref = _time(lin, st.policy, samples.x, samples.ft, reps=reps)
    else:
        t_lin, ref = 0.0, st.local
    kl_step = cfg.constants.base_kl_step * st.step_mult * T
    cs = jax.jit(jax.vmap(lambda d, c, r, p, s, e: c_step(d, c, r, p, s, e, cfg.cstep_max_rounds)))
    t_c, (local, _, info, _) = _time(cs, dyn, qcost, ref, st.local, kl_step, st.eta, reps=reps)
    if cfg.uses_network:
        import optax
        opt = optax.adam(cfg.constants.learning_rate)
        ss = jax.jit(lambda p, o, d, k: s_step(net, opt, p, o, d, k, cfg.sgd_steps, cfg.constants.batch_size, cfg.policy.weight_decay))
        t_s, _ = _time(ss, st.policy, st.opt_state, s_step_data(local, samples), jax.random.key(5), reps=reps)
    else:
        t_s = 0.0
    row.update(rollout_s=t_roll, cost_s=t_cost, dynamics_s=t_dyn, linearise_s=t_lin, cstep_s=t_c, sstep_s=t_s,
               cstep_passes=int(jnp.max(info.passes)))
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (T=20, 300 SGD steps)")
    ap.add_argument("--env", choices=["peg", "linear", "both"], default="both")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--no-stages", action="store_true", help="time the whole step only (skip the per-stage split)")
    ap.add_argument("--impls", default="auto",
                    help="comma-separated physics backends of the peg rows: auto, jax, warp, native (default: %(default)s)")
    ap.add_argument("--out", help="write results (and device, jax version) to this JSON file")
    args = ap.parse_args()
    from vicjax.sim.env import resolve_impl

    impls = [resolve_impl(i) for i in args.impls.split(",") if i]  # refuses an unknown or unusable backend up front
    T = 20 if args.quick else 100
    cfg = MDGPSConfig(sgd_steps=300 if args.quick else 3000)
    rows = []
    if args.env in ("linear", "both"):
        from vicjax.envs import LinearPointMass
        rows.append(bench_env("linear", LinearPointMass(T=T), cfg, args.reps, not args.no_stages))
    if args.env in ("peg", "both"):
        from vicjax.sim import make_env
        for impl in impls:
            rows.append(bench_env("peg", make_env("peg", T=T, impl=impl), cfg, args.reps, not args.no_stages))
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}")
    cols = ["env", "impl", "T", "dX", "dU", "compile_s", "step_s", "rollout_s", "cost_s", "dynamics_s", "linearise_s", "cstep_s", "sstep_s"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(f"{r.get(c):.3f}" if isinstance(r.get(c), float) else "-" if r.get(c) is None else str(r[c])
                                for c in cols) + " |")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": dev.device_kind, "platform": dev.platform, "jax": jax.__version__,
                       "python": platform.python_version(), "quick": args.quick, "results": rows}, f, indent=2)


if __name__ == "__main__":
    main()
