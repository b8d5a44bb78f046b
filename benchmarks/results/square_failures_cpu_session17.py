"""Session 17: the square strategy's misses, classified (48 trials of the default randomisation, key 0;
the output is square_failures_cpu_session17.txt). Run from the repository root."""
import json, sys
import jax, jax.numpy as jnp, numpy as np
from vicjax.sim import load_task, make_env, gearset
n = 48
env = make_env(load_task("square"), control="opspace", T=100)
cond, var = env.default_condition(), env.default_variation()
pol, p = gearset.task_strategy(env, cond)
def ev(p, k):
    s, info = env.rollout_info(pol, p, k, n, cond, 0.0, var)
    return s.success, info.tip_local, info.tilt_deg, info.final_qpos
ok, tip, tilt, fq = map(np.asarray, jax.jit(ev)(p, jax.random.key(0)))
keys = jax.random.split(jax.random.key(0), n)
# work angle per trial (as the env draws it)
wa = []
for k in keys:
    k_model = jax.random.split(k, 3)[0]
    wa.append(float(np.degrees(env.work_angles(k_model, var)[0])))
wa = np.array(wa)
lat = np.hypot(tip[:, :, 0], tip[:, :, 1]) * 1e3
dep = -tip[:, :, 2] * 1e3
print("success", ok.sum(), "/", n)
print("trial ok  start_angle  lat0(mm at t=40) lat_end  depth_max depth_end tilt_end hinge_end(deg)")
for i in range(n):
    print(f"{i:3d} {int(ok[i])} {wa[i]:7.1f} {lat[i,40]:6.2f} {lat[i,-1]:6.2f} {dep[i].max():6.2f} {dep[i,-1]:6.2f} {tilt[i,-1]:5.1f} {np.degrees(fq[i,7]):7.1f}")
