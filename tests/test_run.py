"""Run directories, metrics.jsonl, orbax checkpoints, confidence intervals and plots (vicjax.rundir, run, stats, plots).

The training loop is exercised on a small pure-JAX state of the test's own (noisy gradient
descent on a quadratic, with a typed PRNG key and a NamedTuple inside): that is a real
pytree state going through the real machinery.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats as scipy_stats

from vicjax import plots, rundir, run as R, stats
from vicjax.config import config_diff


# --------------------------------------------------------------------------- a small state


class ToyState(NamedTuple):
    w: jax.Array  # [4]
    opt: dict  # {"m": [4]}
    key: jax.Array  # typed PRNG key
    iteration: jax.Array  # int32


TARGET = jnp.array([1.0, -2.0, 0.5, 3.0])


def toy_init(key):
    return ToyState(w=jax.random.normal(key, (4,)), opt={"m": jnp.zeros(4)}, key=key, iteration=jnp.int32(0))


@jax.jit
def toy_step(state, key):
    k1, k2 = jax.random.split(jax.random.fold_in(key, 7))
    noise = 0.1 * jax.random.normal(k1, (4,))
    g = state.w - TARGET + noise
    m = 0.5 * state.opt["m"] + g
    w = state.w - 0.3 * m
    cost = 0.5 * jnp.sum((w - TARGET) ** 2)
    metrics = {
        "cost_mean": cost,
        "cost": cost + jnp.zeros(3),
        "success_rate": jnp.mean(jax.random.uniform(k2, (4,)) < 0.5),
        "kl": jnp.sum(m**2),
        "eta": jnp.float32(1.0),
        "step_mult": jnp.float32(1.0),
    }
    return ToyState(w, {"m": m}, jax.random.split(state.key)[0], state.iteration + 1), metrics


CONFIG = {"task": "toy", "seed": 0, "iterations": 4, "lr": 0.3}


def _strip(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


# --------------------------------------------------------------------------- confidence intervals


@pytest.mark.parametrize("k,n", [(0, 5), (1, 5), (5, 5), (0, 100), (37, 100), (99, 100), (100, 100), (3, 7), (500, 1000)])
def test_proportion_ci_matches_scipy(k, n):
    res = scipy_stats.binomtest(k, n)
    for method, sp in (("wilson", "wilson"), ("clopper-pearson", "exact")):
        lo, hi = stats.proportion_ci(k, n, 0.95, method)
        ref = res.proportion_ci(0.95, method=sp)
        np.testing.assert_allclose([lo, hi], [ref.low, ref.high], rtol=1e-9, atol=1e-12, err_msg=method)
        assert lo <= k / n <= hi


def test_proportion_ci_closed_forms():
    # Clopper-Pearson at k = 0 and k = n: 1 - (alpha/2)^(1/n) and (alpha/2)^(1/n).
    n, alpha = 10, 0.05
    assert stats.proportion_ci(0, n, method="clopper-pearson") == (0.0, pytest.approx(1 - (alpha / 2) ** (1 / n), rel=1e-12))
    assert stats.proportion_ci(n, n, method="clopper-pearson") == (pytest.approx((alpha / 2) ** (1 / n), rel=1e-12), 1.0)
    # Wilson at k = n: lower bound n / (n + z^2).
    z = 1.959963984540054
    assert stats.proportion_ci(n, n)[0] == pytest.approx(n / (n + z * z), rel=1e-12)
    s = stats.success_summary(np.array([True, False, True, True]))
    assert (s["successes"], s["trials"], s["success_rate"]) == (3, 4, 0.75)
    assert s["ci95"] == list(stats.proportion_ci(3, 4))


@pytest.mark.parametrize("bad", [(-1, 5), (6, 5), (0, 0)])
def test_proportion_ci_rejects_bad_counts(bad):
    with pytest.raises(ValueError, match="successes"):
        stats.proportion_ci(*bad)
    with pytest.raises(ValueError, match="method"):
        stats.proportion_ci(1, 2, method="normal")


# --------------------------------------------------------------------------- run directories


def test_run_dir_new_refuse_force_resume(tmp_path):
    d = tmp_path / "run"
    run = rundir.prepare_run_dir(d, CONFIG)
    doc = json.loads(run.config_path.read_text())
    assert doc["vicjax_run"] == 1 and doc["config"] == CONFIG and run.read_config() == CONFIG
    # what the numbers depend on besides the configuration
    assert doc["jax_version"] == jax.__version__ and doc["xla_flags"] == os.environ.get("XLA_FLAGS", "")
    assert doc["device"] == jax.devices()[0].device_kind
    (d / "metrics.jsonl").write_text('{"iteration": 0}\n')

    with pytest.raises(rundir.RunError, match="already holds a run.*--resume.*--force"):
        rundir.prepare_run_dir(d, CONFIG)
    with pytest.raises(rundir.RunError, match="contradict"):
        rundir.prepare_run_dir(d, CONFIG, resume=True, force=True)
    with pytest.raises(rundir.RunError, match=r"differs from this one in lr: 0.3 -> 0.1"):
        rundir.prepare_run_dir(d, {**CONFIG, "lr": 0.1}, resume=True)
    # allowed to change on resume: the new value is recorded
    rundir.prepare_run_dir(d, {**CONFIG, "iterations": 9}, resume=True, resume_may_change=("iterations",))
    assert rundir.RunDir(d).read_config()["iterations"] == 9
    assert (d / "metrics.jsonl").exists()  # resume keeps the run's files

    # a setting the saved run lacks (a run of another version): refused, naming it
    with pytest.raises(rundir.RunError, match="new: '<absent>' -> 'old way'"):
        rundir.prepare_run_dir(d, {**CONFIG, "iterations": 9, "new": "old way"}, resume=True)
    assert config_diff({"a": {"b": 1}}, {"a": {"b": 1, "c": 2}}) == ["a.c: '<absent>' -> 2"]
    assert config_diff({"a": {"b": 1, "c": 3}}, {"a": {"b": 1, "c": 2}}) == ["a.c: 3 -> 2"]
    assert config_diff({"a": {"b": 1}, "n": 1}, {"a": {"b": 1}, "n": 2}, ignore=("n",)) == []

    # --force removes the run's files but never files it does not know
    (d / "notes.txt").write_text("mine")
    rundir.prepare_run_dir(d, {**CONFIG, "lr": 0.1}, force=True)
    assert not (d / "metrics.jsonl").exists() and (d / "notes.txt").read_text() == "mine"
    assert rundir.RunDir(d).read_config()["lr"] == 0.1


def test_run_dir_refuses_unknown_content_and_nothing_to_resume(tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "thesis.tex").write_text("x")
    with pytest.raises(rundir.RunError, match="holds no vicjax run.*thesis.tex.*--force"):
        rundir.prepare_run_dir(other, CONFIG)
    assert (other / "thesis.tex").read_text() == "x"
    with pytest.raises(rundir.RunError, match="holds no vicjax run"):
        rundir.prepare_run_dir(tmp_path / "empty", CONFIG, resume=True)
    (other / "config.json").write_text('{"something": "else"}')
    with pytest.raises(rundir.RunError, match="not a vicjax run configuration"):
        rundir.RunDir(other).read_config()


# --------------------------------------------------------------------------- metrics.jsonl


def test_write_json_atomic_key_order_and_no_partial_file(tmp_path, monkeypatch):
    path = tmp_path / "r.json"
    obj = {"peg": {"b": 1, "a": 2}, "gear": [np.float32(0.5)]}
    rundir.write_json_atomic(path, obj)
    assert list(json.loads(path.read_text())) == ["gear", "peg"]  # sorted by default
    rundir.write_json_atomic(path, obj, sort_keys=False)
    back = json.loads(path.read_text())
    assert list(back) == ["peg", "gear"] and list(back["peg"]) == ["b", "a"] and back["gear"] == [0.5]
    # a write that fails before the rename (here: the disk refuses the fsync) leaves the previous file

    def refuse(fd):
        raise OSError("no space left on device")

    monkeypatch.setattr(rundir.os, "fsync", refuse)
    with pytest.raises(OSError):
        rundir.write_json_atomic(path, {"x": 1})
    assert json.loads(path.read_text()) == back


def test_metrics_log_append_torn_line_truncate(tmp_path):
    log = rundir.MetricsLog(tmp_path / "m.jsonl")
    for i in range(3):
        log.append({"iteration": i, "cost_mean": np.float32(1.5) / (i + 1), "x": jnp.arange(2), "bad": float("nan")})
    with open(log.path, "a") as f:
        f.write('{"iteration": 3, "cost_')  # a kill -9 in the middle of a write
    rows = log.read()
    assert [r["iteration"] for r in rows] == [0, 1, 2]
    assert rows[0]["x"] == [0, 1] and rows[0]["bad"] is None and rows[1]["cost_mean"] == pytest.approx(0.75)
    kept = log.truncate(2)
    assert [r["iteration"] for r in kept] == [0, 1]
    assert log.path.read_text().count("\n") == 2 and log.read() == kept
    with pytest.raises(rundir.RunError, match="altered by hand"):
        log.truncate(5)
    (tmp_path / "m.jsonl").write_text('{"iteration": 0}\nnot json\n{"iteration": 1}\n')
    with pytest.raises(rundir.RunError, match="line 2 is not valid JSON"):
        log.read()


# --------------------------------------------------------------------------- checkpoints


def _equal_trees(a, b):
    la, lb = jax.tree.leaves(rundir._to_storable(a)), jax.tree.leaves(rundir._to_storable(b))
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)
    )


def test_checkpoint_roundtrip_keep_and_no_overwrite(tmp_path):
    ck = rundir.Checkpointer(tmp_path / "ck", keep=2)
    states = [toy_init(jax.random.key(i)) for i in range(4)]
    for i, s in enumerate(states):
        ck.save(i, s, {"iterations": i})
    assert ck.steps() == [2, 3]
    restored, meta = ck.restore(states[0])
    assert meta["step"] == 3 and meta["iterations"] == 3
    assert _equal_trees(restored, states[3]) and isinstance(restored, ToyState)
    assert jax.dtypes.issubdtype(restored.key.dtype, jax.dtypes.prng_key)
    restored2, _ = ck.restore(jax.eval_shape(toy_init, jax.random.key(0)), step=2)
    assert _equal_trees(restored2, states[2])
    with pytest.raises(rundir.CheckpointError, match="exists already"):
        ck.save(3, states[0])
    ck.close()


def test_checkpoint_incompatible_and_corrupt(tmp_path):
    ck = rundir.Checkpointer(tmp_path / "ck", keep=3)
    s = toy_init(jax.random.key(0))
    ck.save(0, s)
    ck.save(1, s)
    other = s._replace(w=jnp.zeros(5))
    with pytest.raises(rundir.CheckpointError, match=r"does not fit this configuration.*\.w.*float32\[4\] vs .*float32\[5\].*--force"):
        ck.restore(other)
    # corrupt the data files of the latest checkpoint
    for f in (tmp_path / "ck" / "1" / "state").rglob("*"):
        if f.is_file() and f.parent.name == "d":
            f.write_bytes(b"\0" * max(1, f.stat().st_size))
    with pytest.raises(rundir.CheckpointError, match=r"ck/1 is corrupt.*delete .*ck/1 to resume from the checkpoint before it"):
        ck.restore(s)
    restored, meta = ck.restore(s, step=0)
    assert meta["step"] == 0 and _equal_trees(restored, s)
    ck.close()
    with pytest.raises(rundir.CheckpointError, match="no checkpoint"):
        rundir.Checkpointer(tmp_path / "none").restore(s)


# --------------------------------------------------------------------------- the loop


def test_train_loop_resume_equals_uninterrupted(tmp_path):
    full = R.train_loop(rundir.prepare_run_dir(tmp_path / "a", CONFIG), toy_init, toy_step, seed=3, iterations=4)
    assert [r["iteration"] for r in full.rows] == [0, 1, 2, 3] and full.resumed_from == 0
    assert all(r["wall_s"] > 0 for r in full.rows)

    b = tmp_path / "b"
    R.train_loop(rundir.prepare_run_dir(b, CONFIG), toy_init, toy_step, seed=3, iterations=2)
    # a crash after the metrics line of iteration 2 was written, before its checkpoint landed
    with open(b / "metrics.jsonl", "a") as f:
        f.write('{"iteration": 2, "cost_mean": 123.0}\n{"iteration": 3, "co')
    resumed = R.train_loop(rundir.prepare_run_dir(b, CONFIG, resume=True), toy_init, toy_step, seed=3, iterations=4, resume=True)
    assert resumed.resumed_from == 2
    assert _equal_trees(resumed.state, full.state)
    on_disk = rundir.MetricsLog(b / "metrics.jsonl").read()
    assert [r["iteration"] for r in on_disk] == [0, 1, 2, 3]
    assert _strip(on_disk) == _strip(rundir.MetricsLog(tmp_path / "a" / "metrics.jsonl").read())
    assert rundir.Checkpointer(b / "checkpoints").steps() == [2, 3, 4]
    final, step = R.restore_final(rundir.RunDir(b), toy_init, seed=3)
    assert step == 4 and _equal_trees(final, full.state)


def test_train_loop_vmapped_seeds(tmp_path):
    res = R.train_loop(rundir.prepare_run_dir(tmp_path / "s", CONFIG), toy_init, toy_step, seed=5, iterations=2, seeds=2)
    assert res.state.w.shape == (2, 4)
    row = res.rows[-1]
    assert len(row["per_seed"]["cost_mean"]) == 2 and np.array(row["per_seed"]["cost"]).shape == (2, 3)
    assert row["cost_mean"] == pytest.approx(np.mean(row["per_seed"]["cost_mean"]))
    single = R.train_loop(rundir.prepare_run_dir(tmp_path / "one", CONFIG), toy_init, toy_step, seed=6, iterations=2)
    np.testing.assert_allclose(res.state.w[1], single.state.w, rtol=1e-6)
    np.testing.assert_allclose(row["per_seed"]["cost_mean"][1], single.rows[-1]["cost_mean"], rtol=1e-5)


def test_train_loop_keeps_each_seeds_best_checkpoint(tmp_path):
    """Besides the latest ``keep`` checkpoints the loop keeps each seed's best iteration
    (``vicjax.stats.best_checkpoints``), and ``restore_final`` assembles a state from one
    checkpoint per seed."""
    from vicjax import stats

    run = rundir.prepare_run_dir(tmp_path / "b", CONFIG)
    res = R.train_loop(run, toy_init, toy_step, seed=5, iterations=8, seeds=2, keep=2)
    best = stats.best_checkpoints(res.rows)
    assert len(best) == 2 and best[0] != best[1] and min(best) < 7  # this seed's draws: two different early bests
    trained = stats.best_checkpoints(res.rows, start=1)  # the best network's checkpoint (checkpoint 0's is untrained)
    assert rundir.Checkpointer(run.checkpoint_path).steps() == sorted({7, 8, *best, *trained})
    state, steps = R.restore_final(run, toy_init, seed=5, seeds=2, step=best)
    assert steps == best
    for s, b in enumerate(best):
        whole, step = R.restore_final(run, toy_init, seed=5, seeds=2, step=b)
        assert step == b and _equal_trees(jax.tree.map(lambda x: x[s], state), jax.tree.map(lambda x: x[s], whole))
    gone = min(set(range(9)) - {7, 8, *best, *trained})
    with pytest.raises(rundir.CheckpointError, match=f"checkpoints/{gone} is not kept"):
        R.restore_final(run, toy_init, seed=5, seeds=2, step=gone)
    with pytest.raises(ValueError, match="one checkpoint per seed"):
        R.restore_final(run, toy_init, seed=5, seeds=2, step=[7])


def test_train_loop_in_memory_with_after_step(tmp_path):
    """``run=None`` keeps nothing on disk and computes what a run directory's loop does;
    ``after_step`` chooses the state kept and stops the loop."""
    full = R.train_loop(rundir.prepare_run_dir(tmp_path / "a", CONFIG), toy_init, toy_step, seed=3, iterations=3)
    mem = R.train_loop(None, toy_init, toy_step, seed=3, iterations=3)
    assert _equal_trees(mem.state, full.state) and _strip(mem.rows) == _strip(full.rows)
    seen = []

    def after_step(i, previous, state, metrics):
        seen.append((i, float(metrics["cost_mean"])))
        return (previous, True) if i == 1 else (state, False)  # keep the state before iteration 1, stop

    short = R.train_loop(None, toy_init, toy_step, seed=3, iterations=3, after_step=after_step)
    once = R.train_loop(None, toy_init, toy_step, seed=3, iterations=1)
    assert [r["iteration"] for r in short.rows] == [0, 1] and [i for i, _ in seen] == [0, 1]
    assert _equal_trees(short.state, once.state)
    with pytest.raises(ValueError, match="resume needs a run directory"):
        R.train_loop(None, toy_init, toy_step, seed=3, iterations=1, resume=True)


# --------------------------------------------------------------------------- plots


def test_policy_action_stats_linear_gaussian(x64):
    rng = np.random.default_rng(0)
    T, dX, dU = 5, 3, 2
    K, k, L = rng.normal(size=(T, dU, dX)), rng.normal(size=(T, dU)), np.tril(rng.normal(size=(T, dU, dU)))
    x, ft = rng.normal(size=(T, dX)), rng.normal(size=(T, 6))

    def policy_fn(p, xt, ftt, t, eps):
        return p["K"][t] @ xt + p["k"][t] + p["L"][t] @ eps + 0.0 * ftt[0]

    mean, var = plots.policy_action_stats(policy_fn, jax.tree.map(jnp.asarray, {"K": K, "k": k, "L": L}), jnp.asarray(x), jnp.asarray(ft), dU)
    np.testing.assert_allclose(mean, np.einsum("tux,tx->tu", K, x) + k, rtol=1e-12)
    np.testing.assert_allclose(var, np.einsum("tij,tij->ti", L, L), rtol=1e-12)


def test_plots_write_pngs(tmp_path):
    rows = [{"iteration": i, "cost_mean": 10.0 / (i + 1), "success_rate": min(1.0, i / 3)} for i in range(5)]
    rows[1]["cost_mean"] = None
    T = 20
    t = np.linspace(0, 1, T)
    paths = [
        plots.plot_training(rows, tmp_path / "train.png"),
        plots.plot_policy_action(np.stack([np.sin(t)] * 6, 1), np.full((T, 6), 0.01), 0.05, tmp_path / "pa.png", labels=list("abcdef")),
        plots.plot_ftdata(np.stack([np.cos(t)] * 6, 1), 0.05, tmp_path / "ft.png"),
    ]
    for p in paths:
        data = Path(p).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_runaway_seeds_flags_only_a_far_costlier_last_iteration():
    """``runaway_seeds``: the last iteration against each seed's median of the earlier ones
    (single runs and a seed axis), nothing on short histories, missing or non-finite costs."""
    from vicjax import cli
    from vicjax.stats import runaway_seeds

    single = [{"iteration": i, "cost_mean": c} for i, c in enumerate([0.6, 0.4, 0.35])]
    assert runaway_seeds(single) == []
    assert runaway_seeds(single + [{"iteration": 3, "cost_mean": 3.4}]) == []  # 9.7x the median 0.4
    flag = runaway_seeds(single + [{"iteration": 3, "cost_mean": 97.0}])
    assert flag == [{"iteration": 3, "seed": 0, "cost": 97.0, "median": 0.4}]
    assert runaway_seeds(single[:2] + [{"iteration": 2, "cost_mean": 97.0}], min_history=3) == []
    assert runaway_seeds(single[:2] + [{"iteration": 2, "cost_mean": 97.0}])[0]["median"] == pytest.approx(0.5)
    assert runaway_seeds(single + [{"iteration": 3, "cost_mean": 5.0}], factor=5.0)[0]["cost"] == 5.0
    rows = [{"iteration": i, "cost_mean": float(np.mean(c)), "per_seed": {"cost_mean": np.array(c)}}
            for i, c in enumerate([[0.4, 0.76], [0.34, 0.37], [0.37, 0.41], [0.36, 194.0]])]
    flag = runaway_seeds(rows)
    assert [(f["seed"], f["cost"]) for f in flag] == [(1, 194.0)] and flag[0]["median"] == pytest.approx(0.41)
    assert runaway_seeds(rows[:3] + [{**rows[3], "per_seed": {"cost_mean": np.array([0.3, np.nan])}}]) == []
    assert runaway_seeds(rows[:3] + [{"iteration": 3, "success_rate": 1.0}]) == []
    words = cli._runaway_words(flag[0], first_seed=5)
    assert words.startswith("warning: iteration 3: seed 6's samples cost 194, 473x its median 0.41")
    assert "--solver-iterations 8" in words


def test_runaway_iterations_of_one_history():
    """``runaway_iterations``: each iteration against the median of the earlier finite ones."""
    from vicjax.stats import runaway_iterations

    h = [0.76, 0.37, 0.41, 0.34, 0.36, 0.63, 0.56, 0.35, 0.6, 180.3]  # a Table II training history on gear, seed 1
    assert runaway_iterations(h) == [9]
    assert runaway_iterations([0.37, 0.53, 0.62, 0.42, 0.34, 0.32, 510.1, 0.31, 0.27, 0.47]) == [6]
    assert runaway_iterations([50.0, 0.4, 0.4, 0.4]) == []  # the median, not the mean, of the history
    assert runaway_iterations([0.4, 9.0, 0.4, 0.4]) == []  # too little history at iteration 1
    assert runaway_iterations([0.4, 0.4, np.nan, 0.4, 9.0]) == [4]
    assert runaway_iterations([0.4, 0.4, 3.0], factor=5.0) == [2] and runaway_iterations([0.4, 0.4, 3.0]) == []
    assert runaway_iterations([]) == [] and runaway_iterations([0.0, 0.0, 1.0]) == []
