"""Session 18: gear scripted-strategy rollouts (4 x 100 steps) at Newton iteration caps 6 (shipped) / 8 / 12,
interleaved in one process on this CPU: python benchmarks/results/solver_iterations_cost_cpu_session18.py gear 6,8,12"""
import sys, time, dataclasses
import vicjax  # noqa
import jax, numpy as np
from mujoco import mjx
from vicjax.sim import load_task, make_env, gearset
name = sys.argv[1]; its = [int(a) for a in sys.argv[2].split(",")]
fns = {}
for it in its:
    task = load_task(name)
    task.mj_model.opt.iterations = it
    task = dataclasses.replace(task, model=mjx.put_model(task.mj_model))
    env = make_env(task, control="opspace", T=100)
    cond, var = env.default_condition(), env.default_variation()
    pol, p = gearset.task_strategy(env, cond)
    f = jax.jit(lambda p, k, env=env, pol=pol, cond=cond, var=var: env.rollout_info(pol, p, k, 4, cond, 1.0, var)[0].x)
    jax.block_until_ready(f(p, jax.random.key(0)))
    fns[it] = (f, p)
ts = {it: [] for it in its}; xs = {}
for r in range(4):
    for it in its:
        f, p = fns[it]
        t0 = time.perf_counter(); x = jax.block_until_ready(f(p, jax.random.key(r + 1))); ts[it].append(time.perf_counter() - t0)
        xs[(it, r)] = np.asarray(x)
for it in its:
    dev = max(float(np.abs(xs[(it, r)] - xs[(its[0], r)]).max()) for r in range(4))
    print(name, "iterations", it, "best", round(min(ts[it]), 3), "s, all", np.round(ts[it], 2).tolist(), "max |x - x(iters", its[0], ")|", f"{dev:.2e}", flush=True)
