"""Run by tests/test_sharding.py in a subprocess with 4 forced host devices.

Computes the same things unsharded and sharded (``vicjax.sharding``) for the same seeds
and prints one JSON object: for each check the largest difference per output relative to
``max(1, max |unsharded|)`` (and the device count, the per-device shapes seen). The test holds the tolerances.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/_sharding_check.py \\
        [--parts=rollout,toy,seeds,train_lg,train_nn,peg]
"""

from __future__ import annotations

import json
import os
import sys
from typing import NamedTuple

# OpenBLAS' own threads deadlock under XLA:CPU's concurrent LAPACK calls (several host
# devices run their shards at once): one thread each (as vicjax.cli does).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import vicjax  # XLA flags merged before jax starts

import jax
import jax.numpy as jnp
import numpy as np

vicjax.enable_compilation_cache()

from vicjax import sharding as vs  # noqa: E402
from vicjax.envs import LinearPointMass  # noqa: E402
from vicjax.mdgps import MDGPSConfig, MDGPSConstants, init_local_controller, lg_policy_fn, make_train  # noqa: E402
from vicjax.policy import PolicyConfig  # noqa: E402


def maxdiff(a, b) -> dict:
    """Per leaf: ``max |a - b| / max(1, max |a|)`` (floats; NaN where they differ in NaN-ness) or the count of unequal entries."""
    out = {}
    flat_a = jax.tree_util.tree_flatten_with_path(a)[0]
    flat_b = jax.tree.leaves(b)
    for (path, x), y in zip(flat_a, flat_b):
        x, y = np.asarray(x), np.asarray(y)
        name = jax.tree_util.keystr(path)
        if x.dtype == bool or np.issubdtype(x.dtype, np.integer):
            out[name] = float(np.sum(x != y))
        else:
            x, y = x.astype(np.float64), y.astype(np.float64)
            nan_x, nan_y = np.isnan(x), np.isnan(y)
            if np.any(nan_x != nan_y):
                out[name] = float("nan")  # NaN in one run only: fails every tolerance
                continue
            x, y = np.where(nan_x, 0.0, x), np.where(nan_y, 0.0, y)  # NaN in both (e.g. traj_opt's policy_loss): equal
            scale = max(1.0, float(np.max(np.abs(x), initial=0.0)))
            out[name] = float(np.max(np.abs(x - y), initial=0.0)) / scale
    return out


def local_shape(arr) -> list[int]:
    return list(arr.addressable_shards[0].data.shape)


def data_of(state):
    """A TrainState without its PRNG key (compared separately as key data)."""
    return state._replace(key=jax.random.key_data(state.key))


def _train_pair(init, step, mesh, iters=(1, 2)):
    """Two iterations unsharded and with the condition axis sharded: (metrics diffs, state diffs, state)."""
    s = init(jax.random.key(0))
    ms = []
    for i in iters:
        s, m = step(s, jax.random.key(i))
        ms.append(m)
    s_init, s_step = vs.shard_train_step(init, step, mesh)
    q = s_init(jax.random.key(0))
    ns = []
    for i in iters:
        q, n = s_step(q, jax.random.key(i))
        ns.append(n)
    return maxdiff(ms, ns), maxdiff(data_of(s), data_of(q)), q


class ToyState(NamedTuple):
    """A train state shaped like ``TrainState`` (condition-axis fields, replicated rest), no LAPACK."""

    iteration: jax.Array
    key: jax.Array
    conditions: jax.Array  # [M, 3]
    local: jax.Array  # [M, T, 3]
    eta: jax.Array  # [M]
    policy: dict  # replicated "network"


def toy_train(M: int = 4, T: int = 6):
    """``(init, step)`` of a toy loop with the train step's data flow: per-condition rollout-like noise, a
    shared parameter fitted to all conditions (a cross-device mean when sharded), per-condition updates."""
    conds = jnp.linspace(-1.0, 1.0, 3 * M).reshape(M, 3)

    def init(key):
        k1, k2 = jax.random.split(key)
        return ToyState(jnp.zeros((), jnp.int32), k1, conds, jax.random.normal(k2, (M, T, 3)), jnp.ones(M),
                        {"w": jnp.zeros((3, 3)), "b": jnp.zeros(3)})

    @jax.jit
    def step(s, key):
        k_roll, k_next = jax.random.split(jax.random.fold_in(key, s.iteration))
        x = s.local + s.conditions[:, None, :] + 0.1 * jax.random.normal(k_roll, s.local.shape)  # [M,T,3]
        pred = x @ s.policy["w"] + s.policy["b"]
        err = pred - jnp.tanh(x)
        grad_w = jnp.einsum("mti,mtj->ij", x, err) / (M * T)
        policy = {"w": s.policy["w"] - 0.5 * grad_w, "b": s.policy["b"] - 0.5 * jnp.mean(err, (0, 1))}
        cost = jnp.sum(err ** 2, (1, 2))  # [M]
        eta = s.eta * jnp.exp(-0.1 * cost / (1.0 + jnp.mean(cost)))
        local = 0.9 * s.local + 0.1 * jnp.tanh(x)
        new = ToyState(s.iteration + 1, k_next, s.conditions, local, eta, policy)
        return new, {"cost_mean": jnp.mean(cost), "eta_cond": eta, "loss": jnp.mean(err ** 2)}

    return init, step


SMALL = dict(em_iters=5, buffer_size=4, cstep_max_rounds=6, min_samples_per_cluster=10, max_clusters=4)


def main(parts: set[str]) -> dict:
    res: dict = {"devices": len(jax.devices())}
    mesh = vs.make_mesh()
    env = LinearPointMass(T=20, x0_std=0.05)
    cond = env.default_condition()
    M = 4
    conds = jnp.asarray(env.start)[None] + jnp.linspace(-0.1, 0.1, M)[:, None]

    if "rollout" in parts:
        # 1. rollouts: sample axis sharded
        lg = init_local_controller(env, cond, env.T, 1.0)
        N = 8
        plain = jax.jit(lambda p, k, c: env.rollout(lg_policy_fn, p, k, N, c))(lg, jax.random.key(3), cond)
        sh = vs.shard_rollout(env, lg_policy_fn, N, mesh)(lg, jax.random.key(3), cond)
        res["rollout"] = maxdiff(plain, sh)
        res["rollout_local_shape"] = local_shape(sh.x)

        # 2. rollouts of M conditions (condition axis sharded), one controller per condition
        lgs = jax.vmap(lambda c: init_local_controller(env, c, env.T, 1.0))(conds)
        keys = jax.random.split(jax.random.key(4), M)
        plain = jax.jit(jax.vmap(lambda p, k, c: env.rollout(lg_policy_fn, p, k, 2, c)))(lgs, keys, conds)
        sh = vs.shard_condition_rollouts(env, lg_policy_fn, 2, mesh, batched_params=True)(lgs, keys, conds)
        res["cond_rollout"] = maxdiff(plain, sh)
        res["cond_rollout_local_shape"] = local_shape(sh.x)

    if "toy" in parts:
        # 3a. the sharding wrappers on a train-step-shaped toy (no LAPACK): conditions, then seeds
        init, step = toy_train()
        res["toy_metrics"], res["toy_state"], q = _train_pair(init, step, mesh, iters=(1, 2, 3))
        res["toy_local_shape"] = local_shape(q.local)
        res["toy_policy_shape"] = local_shape(q.policy["w"])
        S = 4
        keys0 = jax.random.split(jax.random.key(20), S)
        keys1 = jax.random.split(jax.random.key(21), S)
        v1, vm = jax.jit(jax.vmap(step))(jax.jit(jax.vmap(init))(keys0), keys1)
        z_init, z_step = vs.shard_seeds(init, step, mesh)
        z1, zm = z_step(z_init(keys0), keys1)
        res["toy_seeds_metrics"] = maxdiff(vm, zm)
        res["toy_seeds_state"] = maxdiff(data_of(v1), data_of(z1))
        res["toy_seeds_shape"] = local_shape(z1.policy["w"])

        # 3b. the --devices path: mesh_for_batch and run.train_loop(mesh=...), checkpoints of sharded states
        res["mesh_for_batch"] = {str(b): (m.devices.size if m is not None else 1)
                                 for b in (1, 2, 3, 4, 6, 8) for m in [vs.mesh_for_batch(None, b)]}
        try:
            vs.mesh_for_batch(3, 4)
            res["mesh_for_batch_error"] = None
        except ValueError as e:
            res["mesh_for_batch_error"] = str(e)
        import tempfile

        from vicjax import run as R, rundir

        with tempfile.TemporaryDirectory() as tmp:
            out = {}
            for seeds in (None, 4):
                for name, m in (("plain", None), ("sharded", mesh)):
                    rd = rundir.prepare_run_dir(f"{tmp}/{name}-{seeds}", {"toy": 1, "seeds": seeds})
                    out[name, seeds] = R.train_loop(rd, init, step, seed=3, iterations=2, seeds=seeds, mesh=m)
                # resume a sharded run from its checkpoint for one more iteration
                rd = rundir.prepare_run_dir(f"{tmp}/sharded-{seeds}", {"toy": 1, "seeds": seeds}, resume=True,
                                       resume_may_change=("iterations",))
                resumed = R.train_loop(rd, init, step, seed=3, iterations=3, seeds=seeds, resume=True, mesh=mesh)
                rd = rundir.prepare_run_dir(f"{tmp}/plain-{seeds}", {"toy": 1, "seeds": seeds}, resume=True,
                                       resume_may_change=("iterations",))
                plain3 = R.train_loop(rd, init, step, seed=3, iterations=3, seeds=seeds, resume=True)
                tag = "1" if seeds is None else "seeds"
                res[f"loop_{tag}_rows"] = maxdiff([r["cost_mean"] for r in out["plain", seeds].rows],
                                                  [r["cost_mean"] for r in out["sharded", seeds].rows])
                res[f"loop_{tag}_state"] = maxdiff(data_of(out["plain", seeds].state),
                                                   data_of(out["sharded", seeds].state))
                res[f"loop_{tag}_resumed"] = maxdiff(data_of(plain3.state), data_of(resumed.state))
                res[f"loop_{tag}_resumed_from"] = resumed.resumed_from

    if "seeds" in parts:
        # 3. seeds vmapped and sharded (iLQG alone: traj_opt), S = 4 seeds, one condition each
        init_t, step_t = make_train(MDGPSConfig(algorithm="traj_opt", **SMALL), env)
        S = 4
        keys0 = jax.random.split(jax.random.key(10), S)
        keys1 = jax.random.split(jax.random.key(11), S)
        vs0 = jax.jit(jax.vmap(init_t))(keys0)
        vs1, vm1 = jax.jit(jax.vmap(step_t))(vs0, keys1)
        z_init, z_step = vs.shard_seeds(init_t, step_t, mesh)
        zs1, zm1 = z_step(z_init(keys0), keys1)
        res["seeds_metrics"] = maxdiff(vm1, zm1)
        res["seeds_state"] = maxdiff(data_of(vs1), data_of(zs1))
        res["seeds_local_K_shape"] = local_shape(zs1.local.K)

    if "train_lg" in parts:
        # 4. train steps, iLQG alone, M = 4 conditions sharded, two iterations
        init, step = make_train(MDGPSConfig(algorithm="traj_opt", **SMALL), env, conds)
        res["train_lg_metrics"], res["train_lg_state"], q = _train_pair(init, step, mesh)
        res["train_lg_local_K_shape"] = local_shape(q.local.K)

    if "train_nn" in parts:
        # 5. train steps, MDGPS with a network (S-step over all conditions' samples), M = 4 sharded
        cfg = MDGPSConfig(sgd_steps=30, constants=MDGPSConstants(batch_size=10), policy=PolicyConfig(hidden=(16, 16)), **SMALL)
        init, step = make_train(cfg, env, conds)
        res["train_nn_metrics"], res["train_nn_state"], q = _train_pair(init, step, mesh)
        res["train_nn_local_K_shape"] = local_shape(q.local.K)

    if "peg" in parts:
        # 6. MJX peg rollouts, a short horizon, sample axis sharded
        from vicjax.sim.env import make_env

        penv = make_env(task="peg", T=5)
        pc = penv.default_condition()
        plg = init_local_controller(penv, pc, penv.T, 1.0)
        plain = jax.jit(lambda p, k, c: penv.rollout(lg_policy_fn, p, k, 4, c))(plg, jax.random.key(5), pc)
        sh = vs.shard_rollout(penv, lg_policy_fn, 4, mesh)(plg, jax.random.key(5), pc)
        res["peg_rollout"] = maxdiff(plain, sh)
        res["peg_local_shape"] = local_shape(sh.x)
    return res


if __name__ == "__main__":
    parts = {"rollout", "toy"}
    for a in sys.argv[1:]:
        if a.startswith("--parts="):
            parts = set(a.split("=", 1)[1].split(","))
    print("RESULT " + json.dumps(main(parts)))
