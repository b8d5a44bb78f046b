"""Session 18: 64 fresh samples of the runaway's controller (gear ablation seed 1, checkpoint 3 of the run in
runaway_gear_cpu_session18.py) at a Newton cap of 6 (shipped) or 12: python ... RUN 64 6|12."""
import json, sys, os, dataclasses
import vicjax  # noqa
import jax, jax.numpy as jnp, numpy as np
from mujoco import mjx
from vicjax import jobs, run as R
from vicjax.run import _seed_keys, _init_keys
from vicjax.mdgps import lg_policy_fn
d = sys.argv[1]; n = int(sys.argv[2]); its = int(sys.argv[3])
cfg = json.load(open(f"{d}/config.json"))["config"]
job = jobs.job_from_config(cfg)
tmpl = jax.eval_shape(jax.vmap(job.init), _init_keys(_seed_keys(cfg["seed"], cfg["seeds"]), cfg["seeds"]))
ck = R.Checkpointer(f"{d}/checkpoints", keep=10**6)
st, _ = ck.restore(tmpl, 3)
s1 = jax.tree.map(lambda a: a[1], st)
lg = jax.tree.map(lambda a: a[0], s1.local); cond = jax.tree.map(lambda a: a[0], s1.conditions)
env = job.env
task = env.task
task.mj_model.opt.iterations = its
env = dataclasses.replace(env, task=dataclasses.replace(task, model=mjx.put_model(task.mj_model)))
s, info = jax.jit(lambda k: env.rollout_info(lg_policy_fn, lg, k, n, cond, noise_scale=1.0))(jax.random.key(77))
x = np.asarray(s.x); v = np.linalg.norm(x[:, :, 23:26], axis=-1)
kick = v.max(1) > 0.5
print(f"cap {its}: success {int(np.asarray(s.success).sum())}/{n}; samples with tcp speed > 0.5 m/s: {int(kick.sum())} "
      f"(max speeds {np.round(np.sort(v.max(1))[-4:], 2).tolist()}); max |u| > 50 N: {int((np.abs(np.asarray(s.u)).max((1, 2)) > 50).sum())}", flush=True)
