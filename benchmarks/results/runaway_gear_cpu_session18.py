"""Session 18: the runaway training sample of a gear Table II run, replayed physics substep by substep.

Run first: vicjax-train --task gear --policy nn-ft-first --goal-relative --action-weight 1e-4 --seeds 2
  --iterations 5 --keep 12 --no-progress --no-plots --out /tmp/b/rw_train   (this 2-core CPU)
then: python benchmarks/results/runaway_gear_cpu_session18.py /tmp/b/rw_train (output: the .txt beside it).
Environment ITERS / LSITERS: replay with other Newton / line-search iteration caps; TC: a geom solref time
constant (the explicit contact pairs override it, so it changes nothing)."""
import json, sys
import vicjax  # noqa
import jax, jax.numpy as jnp, numpy as np
import mujoco
from mujoco import mjx
from vicjax import jobs, run as R, control as ctl
from vicjax.run import _seed_keys, _init_keys, iteration_key
d0 = sys.argv[1]
cfg = json.load(open(f"{d0}/config.json"))["config"]
job = jobs.job_from_config(cfg)
tmpl = jax.eval_shape(jax.vmap(job.init), _init_keys(_seed_keys(cfg["seed"], cfg["seeds"]), cfg["seeds"]))
ck = R.Checkpointer(f"{d0}/checkpoints", keep=10**6)
st4, _ = ck.restore(tmpl, 4)
env = job.env
cond = jax.tree.map(lambda a: a[1, 0], st4.conditions)
U = np.asarray(st4.buffer.u)[1, 0, 14]; X = np.asarray(st4.buffer.x)[1, 0, 14]
sk = _seed_keys(cfg["seed"], cfg["seeds"])[1]
k_roll, _ = jax.random.split(iteration_key(sk, 3))
rk = jax.random.split(k_roll, 1)[0]
key = jax.random.split(rk, 4)[2]
k_model, k_sense, k_eps = jax.random.split(key, 3)
var = env.default_variation()
model, q0 = env._trial_model(k_model, cond, var)
import os
if os.environ.get("ITERS"):
    model = model.replace(opt=model.opt.replace(iterations=int(os.environ["ITERS"]), ls_iterations=int(os.environ.get("LSITERS", "8"))))
if os.environ.get("TC"):
    import numpy as _np
    gs = _np.asarray(model.geom_solref).copy(); gs[:, 0] = float(os.environ["TC"])
    model = model.replace(geom_solref=jnp.asarray(gs, model.geom_solref.dtype))
print("opt iterations", model.opt.iterations, "ls", model.opt.ls_iterations, "solref0", _np.asarray(model.geom_solref)[0] if os.environ.get("TC") else "shipped")
d = env._initial_data(model, q0, env.work_angles(k_model, var))
arm, gains = env.arm, env.gains
@jax.jit
def sub(d, u):
    tau = ctl.command(env.control, d, u, cond.q_star, arm, gains)
    return mjx.step(model, d.replace(ctrl=tau.astype(d.ctrl.dtype)))
@jax.jit
def fwd(d):
    return mjx.com_pos(model, mjx.kinematics(model, d))
m = env.task.mj_model
def gname(i): return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(i))
np.set_printoptions(precision=4, suppress=True, linewidth=220)
for t in range(9):
    x = np.asarray(env.observe(d, jnp.zeros(6)))
    print(f"t={t} obs tcp {x[14:17]} recorded {X[t, 14:17]}")
    for s in range(env.n_substeps):
        d = sub(d, jnp.asarray(U[t], jnp.float32))
        if t == 5:
            qv = np.asarray(d.qvel)
            J = np.asarray(ctl.tip_jacobian(d, arm))
            vt = J @ qv[np.asarray(arm.dof_adr)]
            ef = np.asarray(d._impl.efc_force) if hasattr(d._impl, "efc_force") else np.asarray(d.efc_force)
            print(f"   sub {s:2d}: tcp vel {vt[:3]} m/s, |efc_force| max {np.abs(ef).max():.1f} sum {np.abs(ef).sum():.1f}, arm qvel max {np.abs(qv[np.asarray(arm.dof_adr)]).max():.3f}, all qvel max {np.abs(qv).max():.3f} (nv {qv.size})")
            c = d._impl.contact
            dist = np.asarray(c.dist); geom = np.asarray(c.geom); frame = np.asarray(c.frame)
            pen = np.where(dist < 0)[0]
            if len(pen):
                worst = pen[np.argsort(dist[pen])[:4]]
                desc = "; ".join(f"{gname(geom[j,0])}-{gname(geom[j,1])} {dist[j]*1e3:.2f}mm n={frame[j,0]}" for j in worst)
                print(f"   sub {s:2d}: {len(pen)} penetrating; worst: {desc}")
    d = fwd(d)
