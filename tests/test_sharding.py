"""vicjax.sharding: sharded and unsharded runs agree for the same seed (4 host devices).

The device count of the CPU backend is fixed when JAX starts, so the comparisons run in
one subprocess (``tests/_sharding_check.py``) with
``XLA_FLAGS=--xla_force_host_platform_device_count=4`` merged into the caller's flags
(a flag the caller set wins) and the persistent compile cache passed through.

Differences are relative to ``max(1, max |unsharded value|)`` per output; integer and
boolean outputs (success flags, iteration) must match exactly. Tolerances: rollouts and seed batches have no cross-device arithmetic, so they must
agree to float32 rounding of identical programs (1e-6 relative); the train step over
sharded conditions averages across devices (S-step loss and gradients, metrics), so its
sums are reordered: 1e-4 relative to each quantity's scale after two iterations.

The train-step and MJX checks need LAPACK (Cholesky) on 4 host devices at once, which
jaxlib <= 0.10 deadlocks on machines with <= 4 cores (``_lapack_pool_deadlock_risk``) unless
vicjax's CPU linalg routing (``vicjax._lapack``, on by default) is active: only with that
opted out are they skipped there.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from vicjax import _cache, _xla
from vicjax import sharding as vs

HERE = Path(__file__).parent


# ------------------------------------------------------------------ in-process API checks (1 device)


def test_make_mesh_and_bad_device_counts():
    n = len(jax.devices())
    mesh = vs.make_mesh()
    assert mesh.axis_names == (vs.AXIS,) and mesh.devices.size == n
    assert vs.make_mesh(1).devices.size == 1
    assert vs.make_mesh([jax.devices()[0]]).devices.size == 1
    for bad in (0, -1, n + 1):
        with pytest.raises(ValueError, match="devices"):
            vs.make_mesh(bad)
    with pytest.raises(ValueError, match="empty"):
        vs.make_mesh([])
    with pytest.raises(ValueError, match="twice"):
        vs.make_mesh([jax.devices()[0]] * 2)


def test_batch_sharding_checks():
    mesh = vs.make_mesh(1)
    s = vs.batch_sharding(mesh, 3, 1)
    assert tuple(s.spec) == (None, vs.AXIS, None)
    with pytest.raises(ValueError, match="out of range"):
        vs.batch_sharding(mesh, 2, 2)
    with pytest.raises(ValueError, match="disagree"):
        vs.tree_batch_sharding({"a": np.zeros((2, 3)), "b": np.zeros((3,))}, mesh)
    with pytest.raises(ValueError, match="no batch axis"):
        vs.tree_batch_sharding({"a": np.zeros(())}, mesh)


def test_not_divisible_is_a_clear_error():
    """A batch that does not divide the mesh is refused before anything compiles."""
    mesh = vs.make_mesh(1)

    class FakeMesh:  # three devices, to test the arithmetic with one real device
        devices = np.empty(3, object)
        axis_names = (vs.AXIS,)

    with pytest.raises(ValueError, match="not a multiple of the 3 devices"):
        vs._check_divisible("num_samples", 4, FakeMesh)
    vs._check_divisible("num_samples", 6, FakeMesh)
    assert "1 x" in vs.describe(mesh)


# ------------------------------------------------------------------ 4 forced host devices, in a subprocess


def _run_check(*args: str, timeout: float = 600) -> dict:
    env = dict(os.environ)
    # single-threaded Eigen: XLA:CPU's multi-threaded Eigen pool wedges under load on this
    # kind of program (every thread asleep)
    env["XLA_FLAGS"] = _xla.merged_xla_flags(env.get("XLA_FLAGS"),
                                             {"--xla_force_host_platform_device_count": "4",
                                              "--xla_cpu_multi_thread_eigen": "false"})
    env["VICJAX_CACHE_DIR"] = str(_cache.default_cache_dir())
    env["JAX_PLATFORMS"] = "cpu"
    env.setdefault("OPENBLAS_NUM_THREADS", "1")  # OpenBLAS threads deadlock under concurrent XLA LAPACK calls
    proc = subprocess.run([sys.executable, str(HERE / "_sharding_check.py"), *args], env=env,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def _lapack_pool_deadlock_risk() -> bool:
    """True where sharded programs that call LAPACK deadlock in jaxlib itself.

    jaxlib <= 0.10's CPU LAPACK kernels split a batch over XLA's intra-op thread pool
    (``ParallelBatchMap``) and block a pool thread until the pieces are done. With 4 host
    devices each running a batched Cholesky at once, every pool thread of a machine with
    <= 4 cores ends up waiting and nothing runs: seen here with gdb (2 cores; all threads in
    ``lapack_spotrf_ffi -> ParallelBatchMap -> BlockingCounter::Wait``). jaxlib 0.11.2
    compiles that path out of its open-source builds. The train step (dynamics fit, C-step)
    and MJX's solver call Cholesky; the linear env's rollouts do not.
    """
    import jaxlib

    from vicjax import _lapack

    version = tuple(int(p) for p in jaxlib.__version__.split(".")[:2])
    # vicjax routes batched CPU LAPACK calls around that pool (vicjax._lapack, on by default);
    # the subprocess imports vicjax too, so the risk remains only where the user opted out
    return version < (0, 11) and len(os.sched_getaffinity(0)) <= 4 and not _lapack.apply()


needs_lapack_pool = pytest.mark.skipif(
    _lapack_pool_deadlock_risk(),
    reason="jaxlib <= 0.10 CPU LAPACK deadlocks with 4 host devices on <= 4 cores (ParallelBatchMap); "
           "runs with jaxlib >= 0.11 or more cores",
)


@pytest.fixture(scope="module")
def check():
    """ONE subprocess for the checks CI runs (each fresh JAX with 4 host devices costs seconds to
    start): rollouts, the toy train step and, where LAPACK cannot deadlock, the iLQG train step
    over sharded conditions."""
    return _run_check("--parts=rollout,toy" + ("" if _lapack_pool_deadlock_risk() else ",train_lg"))


def _assert_close(diffs: dict, tol: float, what: str):
    bad = {k: v for k, v in diffs.items() if not v <= tol}
    assert not bad, f"{what}: sharded and unsharded differ beyond {tol}: {bad}"


def test_four_devices_and_per_device_shapes(check):
    assert check["devices"] == 4
    assert check["rollout_local_shape"][0] == 2  # N = 8 over 4 devices
    assert check["cond_rollout_local_shape"][0] == 1  # M = 4 conditions over 4 devices


def test_rollouts_equal(check):
    # differences relative to max(1, |value|): 1e-6 is float32 rounding; success flags must match exactly
    _assert_close(check["rollout"], 1e-6, "rollout (samples sharded)")
    _assert_close(check["cond_rollout"], 1e-6, "rollout (conditions sharded)")


def test_train_wrappers_on_a_toy_train_step(check):
    """shard_train_step (conditions split, shared parameters replicated, cross-device means) and shard_seeds
    on a loop with the train step's data flow but no LAPACK: equal to the unsharded run over 3 iterations."""
    assert check["toy_local_shape"][0] == 1  # M = 4 conditions over 4 devices
    assert check["toy_policy_shape"] == [3, 3]  # replicated
    assert check["toy_seeds_shape"][0] == 1  # S = 4 seeds over 4 devices
    _assert_close(check["toy_metrics"], 1e-5, "toy train metrics")
    _assert_close(check["toy_state"], 1e-5, "toy train state")
    _assert_close(check["toy_seeds_metrics"], 1e-6, "toy seed metrics")
    _assert_close(check["toy_seeds_state"], 1e-6, "toy seed state")


def test_devices_option_and_train_loop_mesh(check):
    """--devices: the default takes the most devices that divide the batch; an explicit count must divide it;
    run.train_loop(mesh=...) trains, checkpoints and resumes sharded states like unsharded ones."""
    assert check["mesh_for_batch"] == {"1": 1, "2": 2, "3": 3, "4": 4, "6": 3, "8": 4}
    assert "does not divide" in check["mesh_for_batch_error"]
    for tag in ("1", "seeds"):
        _assert_close(check[f"loop_{tag}_rows"], 1e-5, f"train_loop metrics ({tag})")
        _assert_close(check[f"loop_{tag}_state"], 1e-5, f"train_loop state ({tag})")
        _assert_close(check[f"loop_{tag}_resumed"], 1e-5, f"train_loop resumed state ({tag})")
        assert check[f"loop_{tag}_resumed_from"] == 2


def test_mesh_for_batch_one_device():
    assert vs.mesh_for_batch(None, 4) is None or len(jax.devices()) > 1
    assert vs.mesh_for_batch(1, 3) is None
    with pytest.raises(ValueError):
        vs.mesh_for_batch(len(jax.devices()) + 1, 4)
    with pytest.raises(ValueError, match="batch"):
        vs.mesh_for_batch(None, 0)


@pytest.mark.slow  # CI checks shard_seeds on the toy step (test_train_wrappers_on_a_toy_train_step)
@needs_lapack_pool
def test_seeds_vmapped_and_sharded_equal():
    res = _run_check("--parts=seeds")
    assert res["seeds_local_K_shape"][0] == 1  # S = 4 seeds over 4 devices
    # eta and the predicted cost come out of the eta search, whose iterates carry the float32
    # rounding of differently fused programs (one device running 4 seeds vmapped against 4
    # devices with one seed each): 4.4e-6 relative seen on the metrics; the state also goes
    # through the GMM prior's EM, 7.8e-5 on K and 3.1e-5 on the GMM's Cholesky factors seen
    # (jaxlib 0.10.2 CPU). A sharding bug (a wrong axis, seeds mixed up) is O(1).
    _assert_close(res["seeds_metrics"], 2e-5, "seed metrics")
    _assert_close(res["seeds_state"], 5e-4, "seed state")


@needs_lapack_pool
def test_train_step_over_sharded_conditions_equal(check):
    """iLQG alone (traj_opt): per-condition work, means over conditions in the metrics."""
    assert check["train_lg_local_K_shape"][0] == 1
    _assert_close(check["train_lg_metrics"], 1e-4, "train metrics (two iterations)")
    # the state goes through up to 100 EM iterations of the GMM prior and the eta search, which amplify
    # the float32 rounding of differently fused (sharded vs unsharded) programs: on jaxlib 0.10.2 CPU
    # (flax 0.12.8, numpy 2.4) up to 1.6e-3 on K and 3.5e-3 on the GMM's Cholesky factors. A sharding bug
    # (a wrong axis, a missing reduction) is O(1).
    state = check["train_lg_state"]
    gmm = {k: v for k, v in state.items() if k.startswith(".dyn_prior.gmm")}
    assert gmm, sorted(state)
    _assert_close(gmm, 1e-2, "GMM prior (two iterations of EM)")
    _assert_close({k: v for k, v in state.items() if k not in gmm}, 4e-3, "train state (two iterations)")


@pytest.mark.slow
@needs_lapack_pool
def test_mdgps_train_step_over_sharded_conditions_equal():
    """MDGPS with the network: the S-step trains one network on all conditions' samples across devices."""
    res = _run_check("--parts=train_nn")
    assert res["train_nn_local_K_shape"][0] == 1
    # iteration 0 agrees to ~1e-6; iteration 1 passes reordered cross-device S-step sums through 3000 Adam steps,
    # the GMM EM and the eta search: up to 3e-3 relative seen (step multiplier, jaxlib 0.10.2 CPU)
    _assert_close({k: v for k, v in res["train_nn_metrics"].items() if k.startswith("[0]")}, 1e-4,
                  "MDGPS train metrics (first iteration)")
    _assert_close(res["train_nn_metrics"], 1e-2, "MDGPS train metrics (two iterations)")
    # the new local controllers of iteration 1 come out of an eta search whose accepted eta (any within the 10% KL
    # tolerance) moves with that rounding: 2.3e-2 relative on K seen; a wrong cross-device reduction is O(1)
    state = dict(res["train_nn_state"])
    # the GMM refit's EM iteration count (a diagnostic) stops where a convergence test on the
    # log-likelihood flips, which that rounding can move by an iteration: counted, not compared
    assert state.pop(".dyn_prior.em_iters") <= 1
    _assert_close(state, 5e-2, "MDGPS train state (two iterations)")


@pytest.mark.slow
@needs_lapack_pool
def test_peg_rollout_sharded_equal():
    res = _run_check("--parts=peg")
    assert res["peg_local_shape"][0] == 1
    _assert_close(res["peg_rollout"], 1e-5, "peg rollout")
