"""Train the session-16 peg full-protocol cell (3 seeds vmapped, as experiments.py) and classify the
evaluation failures of each seed from the final tip (depth, lateral) and tilt."""
import dataclasses, json, numpy as np, jax, jax.numpy as jnp
import vicjax
from vicjax import experiments as E, jobs
st = dataclasses.replace(E.FULL, tasks=("peg",), methods=("opspace",), table2=False, beyond=False, action_weight=1e-4)
job = jobs.build_job(task="peg", method="opspace", policy="lg", iterations=st.iterations, rollouts=st.rollouts,
                     seed=0, seeds=3, action_weight=1e-4)
train = E.train_seeds(job, st, print)
env = job.env
spec = env.task.spec
out = {}
for s in range(3):
    state = jax.tree.map(lambda a: a[s], train["state"])
    fn, params = job.policy(state, "lg")
    nominal = jax.tree.map(lambda a: a[0], state.conditions)
    kdir, ktrial = jax.random.split(jax.random.fold_in(jax.random.key(st.eval_seed), s))
    keys = jax.random.split(ktrial, st.trials)
    run = jax.jit(jax.vmap(lambda k: env.rollout_info(fn, params, k, 1, nominal, noise_scale=0.0)))
    samples, info = run(keys)
    tip = np.asarray(info.tip_local[:, 0, -1]); tilt = np.asarray(info.tilt_deg[:, 0, -1]); ok = np.asarray(samples.success[:, 0])
    depth = -tip[:, 2]; lat = np.linalg.norm(tip[:, :2], axis=1)
    fail = ~ok
    cls = {"seated": int(ok.sum()),
           "short (lateral ok, depth < success)": int((fail & (lat <= spec.success_lateral) & (depth < spec.success_depth)).sum()),
           "lateral miss (> 0.5 mm)": int((fail & (lat > spec.success_lateral)).sum()),
           "tilt only": int((fail & (lat <= spec.success_lateral) & (depth >= spec.success_depth)).sum())}
    out[s] = {"classes": cls, "fail_depth_mm": np.round(1e3 * depth[fail], 1).tolist(),
              "fail_lateral_mm": np.round(1e3 * lat[fail], 2).tolist(), "fail_tilt": np.round(tilt[fail], 1).tolist()}
    print(s, json.dumps(out[s]), flush=True)
json.dump(out, open("/tmp/b/seed2diag.json", "w"))
