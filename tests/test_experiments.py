"""The Table I / Table II experiment runner (``vicjax.experiments``, ``benchmarks/experiments.py``).

Fast tests: the bookkeeping (convergence rule on hand-made histories, pooled counts and the
Wilson interval against its closed form, the planned grid of the full setting, the moved
condition keeps the controller's goal) and one end-to-end run of the runner on the linear
test system (cells, trial counts, histories, JSON round trip, tables).
The reduced setting on ``peg`` (MJX) is in ``test_experiments_peg.py``, a file of its own
so that the test runner's per-file scheduling starts it beside these.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import statistics
from pathlib import Path
from types import SimpleNamespace
from typing import NamedTuple

import jax

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from _scripts import load_benchmark
from vicjax import experiments as E

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ bookkeeping (no JAX programs)


def test_convergence_rule():
    # success from iteration 3; converges when two 100% iterations in a row change cost < 5%
    succ = [0.0, 0.0, 0.25, 1.0, 1.0, 1.0]
    cost = [10.0, 8.0, 6.0, 5.0, 4.0, 3.9]
    assert E.convergence(succ, cost, 0.05, 2) == (3, 6)  # 5 -> 4 is 20%, 4 -> 3.9 is 2.5%
    assert E.convergence(succ, cost, 0.25, 2) == (3, 5)
    assert E.convergence(succ, cost, 0.25, 3) == (3, 6)
    assert E.convergence([0, 0, 0], [3, 2, 1]) == (None, None)
    assert E.convergence([1.0], [1.0], 0.05, 1) == (1, 1)
    assert E.convergence([1.0, 0.75, 1.0], [1.0, 1.0, 1.0]) == (1, None)  # a dip breaks the run
    with pytest.raises(ValueError, match="same length"):
        E.convergence([1, 1], [1.0])


def test_best_iteration_rule():
    """The highest sample success, then the lowest cost, then the earliest; NaN is worst."""
    from vicjax.stats import best_checkpoints, best_iteration

    assert best_iteration([0.5, 1.0, 1.0, 0.75], [0.9, 0.5, 0.4, 0.1]) == 2
    assert best_iteration([1.0, 1.0], [0.4, 0.4]) == 0  # a tie: the earliest
    assert best_iteration([0.25], [3.0]) == 0
    assert best_iteration([1.0, 1.0, 0.0], [float("nan"), 0.7, 0.1]) == 1
    assert best_iteration([float("nan"), 0.5], [0.1, 0.9]) == 1
    with pytest.raises(ValueError, match="non-zero length"):
        best_iteration([], [])
    # metrics rows: one seed, then two (per_seed), then rows that lack the metrics
    rows = [{"iteration": i, "success_rate": s, "cost_mean": c} for i, (s, c) in enumerate([(0.5, 2.0), (1.0, 0.9), (0.25, 9e3)])]
    assert best_checkpoints(rows) == [1]
    two = [{"iteration": i, "success_rate": 0.5, "cost_mean": 1.0, "per_seed": {"success_rate": s, "cost_mean": c}}
           for i, (s, c) in enumerate([([1.0, 0.5], [0.4, 1.0]), ([1.0, 0.75], [0.3, 2.0]), ([0.0, 0.75], [5e3, 0.5])])]
    assert best_checkpoints(two) == [1, 2]
    assert best_checkpoints([]) == [] and best_checkpoints([{"iteration": 0, "cost_mean": 1.0}]) == []
    assert best_checkpoints(two, start=2) == [2, 2] and best_checkpoints(rows[:1], start=1) == []
    with pytest.raises(ValueError, match="start must be >= 0"):
        best_checkpoints(rows, start=-1)
    with pytest.raises(ValueError, match="select must be one of last, best"):
        dataclasses.replace(E.REDUCED, select="median")
    # files written before the setting existed mean "last"
    d = E.settings_to_dict(E.REDUCED)
    del d["select"]
    assert E.same_settings(d, E.REDUCED) and not E.same_settings(d, dataclasses.replace(E.REDUCED, select="best"))


def _wilson(k, n, z=statistics.NormalDist().inv_cdf(0.975)):
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return c - h, c + h


def test_pooled_counts_and_wilson_interval():
    per = [{"successes": 9, "trials": 10}, {"successes": 6, "trials": 10}, {"successes": 10, "trials": 10}]
    r = E.pooled(per)
    assert (r["successes"], r["trials"]) == (25, 30)
    assert r["success_rate"] == pytest.approx(25 / 30)
    assert r["seed_rates"] == [0.9, 0.6, 1.0]
    lo, hi = _wilson(25, 30)
    assert r["ci95"] == pytest.approx([lo, hi], abs=1e-12)
    assert lo < 25 / 30 < hi
    r0 = E.pooled([{"successes": 0, "trials": 100}])
    assert r0["ci95"][0] == pytest.approx(0.0, abs=1e-12) and r0["ci95"][1] == pytest.approx(_wilson(0, 100)[1])


def test_planned_grid_of_full_and_reduced_settings():
    cells = E.planned_cells(E.FULL)
    t1 = [c for c in cells if c[0] == "table1"]
    assert len(t1) == 20 and {(c[1], c[2]) for c in t1} == {(t, m) for t in E.TABLE1_TASKS for m in E.TABLE1_METHODS}
    assert all(c[3] == "lg" for c in t1)  # Table I rows are iLQG (local controller) rows
    assert all(c[6] == (c[3],) for c in t1)
    t2 = [c for c in cells if c[0] == "table2"]
    # the iLQG row is the local controller the network was trained with: one nn run, two rows
    assert [(c[3], c[6]) for c in t2] == [("nn", ("nn", "lg")), ("nn-ft-first", ("nn-ft-first",))]
    assert all(c[1] == "gear" and c[2] == "opspace" and c[4] == 1 and c[5] == (0.0, 0.01, 0.02, 0.05) for c in t2)
    beyond = [c for c in cells if c[0] == "beyond"]
    assert len(beyond) == 1 and beyond[0][4] == 5 and beyond[0][6] == ("nn", "lg")
    assert beyond[0][5] == (0.0, 0.01, 0.02, 0.05, 0.1)
    assert E.FULL.seeds >= 3 and E.FULL.trials >= 100 and E.FULL.iterations == 10 and E.FULL.rollouts == 4
    red = E.planned_cells(E.REDUCED)
    assert [(c[1], c[2]) for c in red] == [("peg", "kinematic"), ("peg", "opspace")]
    # the reduced setting is the published peg cell of ours (search twist, action weight 1e-4), CI-sized
    assert (E.REDUCED.search, E.REDUCED.action_weight, E.REDUCED.iterations, E.REDUCED.seeds, E.REDUCED.trials) == (
        "twist", 1e-4, 2, 2, 16)
    assert [E.cell_search(E.REDUCED, c[2]) for c in red] == [None, "twist"]
    # the scripted search exists for the MJX tasks only: refused when a setting is made, not cells later
    with pytest.raises(ValueError, match="cell table1:linear:opspace:lg:1: --search twist adds the scripted wrench"):
        dataclasses.replace(E.REDUCED, tasks=("peg", "linear"))
    with pytest.raises(ValueError, match="cell table2:linear:opspace:.*--search twist adds"):
        dataclasses.replace(E.FULL, tasks=(), methods=(), table2_task="linear", search="twist")
    assert dataclasses.replace(E.REDUCED, tasks=("linear",), methods=("kinematic",)).search == "twist"  # no ours cell
    with pytest.raises(ValueError, match="unknown task"):
        dataclasses.replace(E.FULL, tasks=("pegg",))
    with pytest.raises(ValueError, match="unknown method"):
        dataclasses.replace(E.FULL, methods=("ours",))
    with pytest.raises(ValueError, match="--seeds must be >= 1"):
        dataclasses.replace(E.FULL, seeds=0)


def test_cell_keys_selection_and_settings_round_trip():
    keys = [E.cell_key(c) for c in E.planned_cells(E.FULL)]
    assert keys[0] == "table1:peg:kinematic:lg:1" and "beyond:gear:opspace:nn:5" in keys and len(set(keys)) == len(keys)
    sel = E.select_cells(E.FULL, ["table2:gear:opspace:nn:1", "table1:mesh:torque:lg:1"])
    assert [E.cell_key(c) for c in sel] == ["table1:mesh:torque:lg:1", "table2:gear:opspace:nn:1"]  # planned order
    assert E.select_cells(E.FULL) == E.planned_cells(E.FULL)
    with pytest.raises(ValueError, match="not planned.*planned: table1:peg:kinematic:lg:1"):
        E.select_cells(E.REDUCED, ["table1:gear:opspace:lg:1"])
    for s in (E.FULL, E.REDUCED, dataclasses.replace(E.FULL, offsets=(0.03,), devices=2)):
        assert E.settings_from_dict(json.loads(json.dumps(dataclasses.asdict(s)))) == s
        assert E.settings_to_dict(s) == json.loads(json.dumps(dataclasses.asdict(s)))
    with pytest.raises(ValueError, match="unknown Settings fields: colour"):
        E.settings_from_dict({"colour": 1})
    with pytest.raises(ValueError, match="unknown task"):
        E.settings_from_dict({"tasks": ["pegg"]})


def test_action_weight_setting_and_older_results_files():
    s = dataclasses.replace(E.FULL, action_weight=1e-4)
    assert E.settings_from_dict(E.settings_to_dict(s)) == s
    old = E.settings_to_dict(E.FULL)
    del old["action_weight"]  # a results file written before the field existed
    assert E.same_settings(old, E.FULL) and not E.same_settings(old, s)
    assert not E.same_settings({"colour": 1}, E.FULL) and not E.same_settings(None, E.FULL)
    for bad in (-1.0, float("nan"), "1e-4", True):
        with pytest.raises(ValueError, match="--action-weight must be a finite number"):
            dataclasses.replace(E.FULL, action_weight=bad)
    st = dataclasses.replace(E.FULL, tasks=("peg",), methods=("opspace",), beyond=False, table2=False)
    part = _fake_results(st, ["table1:peg:opspace:lg:1"], "1")
    del part["settings"]["action_weight"]
    assert [c["group"] for c in E.merge_results(st, [part])["cells"]] == ["table1:peg:opspace:lg:1"]
    with pytest.raises(ValueError, match="other settings.*action_weight"):
        E.merge_results(dataclasses.replace(st, action_weight=1e-4), [part])
    md = E.results_markdown({**E.merge_results(dataclasses.replace(st, action_weight=1e-4), []),
                             "machine": {"device_kind": "cpu", "platform": "cpu", "devices": 1, "host_cpus": 2,
                                         "jax": "x"}})
    assert "cost action weight 0.0001 (default 1e-3)" in md
    assert "action penalty measured from" not in md


def test_protocol_setting_and_older_results_files():
    """The runner's default is the paper protocol; a results file written before the protocol
    setting existed ran under the unknown-angle one and is read so (it resumes and merges only
    with ``--protocol unknown-angle``)."""
    assert E.FULL.protocol == "paper"
    unknown = dataclasses.replace(E.FULL, protocol="unknown-angle")
    old = E.settings_to_dict(E.FULL)
    del old["protocol"]
    assert E.settings_from_dict(old).protocol == "unknown-angle"
    assert E.same_settings(old, unknown) and not E.same_settings(old, E.FULL)
    assert E.settings_from_dict(E.settings_to_dict(E.FULL)) == E.FULL  # a stored protocol is kept


def test_action_ref_setting():
    s = dataclasses.replace(E.FULL, action_ref="init")
    assert E.settings_from_dict(E.settings_to_dict(s)) == s
    old = E.settings_to_dict(E.FULL)
    del old["action_ref"]  # a results file written before the field existed
    assert E.same_settings(old, E.FULL) and not E.same_settings(old, s)
    with pytest.raises(ValueError, match="--action-ref must be one of zero, init"):
        dataclasses.replace(E.FULL, action_ref="preload")
    st = dataclasses.replace(E.FULL, tasks=("peg",), methods=("opspace",), beyond=False, table2=False, action_ref="init")
    md = E.results_markdown({**E.merge_results(st, []), "machine": {"device_kind": "cpu", "platform": "cpu", "devices": 1,
                                                                   "host_cpus": 2, "jax": "x"}})
    assert "action penalty measured from the initial controller's action (preload) (default zero)" in md


def test_cost_points_and_search_settings():
    from vicjax import config as C
    from vicjax.sim.env import SEARCHES

    assert C.SEARCHES == tuple(SEARCHES)  # the configuration's choices agree with the environment's registry
    s = dataclasses.replace(E.FULL, cost_points="axis", search="twist")
    assert E.settings_from_dict(E.settings_to_dict(s)) == s
    old = E.settings_to_dict(E.FULL)
    del old["cost_points"], old["search"]  # a results file written before the fields existed
    assert E.same_settings(old, E.FULL) and not E.same_settings(old, s)
    with pytest.raises(ValueError, match="--cost-points must be one of plane, axis"):
        dataclasses.replace(E.FULL, cost_points="yaw")
    with pytest.raises(ValueError, match="--search must be one of twist"):
        dataclasses.replace(E.FULL, search="spiral")
    # the search is ours only: the baselines have no operational-space wrench to add it to
    assert [E.cell_search(s, m) for m in ("kinematic", "torque", "torque-ft", "opspace", "opspace-ft")] == [
        None, None, None, "twist", "twist"]
    assert E.cell_search(E.FULL, "opspace") is None
    st = dataclasses.replace(s, tasks=("square",), methods=("opspace",), beyond=False, table2=False)
    md = E.results_markdown({**E.merge_results(st, []), "machine": {"device_kind": "cpu", "platform": "cpu", "devices": 1,
                                                                   "host_cpus": 2, "jax": "x"}})
    assert "cost points axis (default plane)" in md and "residual on the task's scripted press-and-search" in md
    # the commanded-wrench limit: ours only, recorded, read back, said in the settings line, validated
    lim = dataclasses.replace(st, action_limit=[20, 2])
    assert lim.action_limit == (20.0, 2.0) and E.settings_from_dict(E.settings_to_dict(lim)) == lim
    assert E.same_settings(old, E.FULL) and not E.same_settings(E.settings_to_dict(lim), st)
    assert [E.cell_action_limit(lim, m) for m in ("kinematic", "torque", "opspace-ft")] == [None, None, (20.0, 2.0)]
    md = E.results_markdown({**E.merge_results(lim, []), "machine": {"device_kind": "cpu", "platform": "cpu", "devices": 1,
                                                                    "host_cpus": 2, "jax": "x"}})
    assert "ours' commanded wrench limited to 20 N / 2 N m" in md
    for bad in ((20.0,), (20.0, -1.0)):
        with pytest.raises(ValueError, match="--action-limit"):
            dataclasses.replace(E.FULL, action_limit=bad)
    # goal-relative controllers: recorded, read back, said in the settings line, refused unless a bool
    g = dataclasses.replace(st, goal_relative=True)
    assert E.settings_from_dict(E.settings_to_dict(g)) == g
    del old["goal_relative"]
    assert E.same_settings(old, E.FULL) and not E.same_settings(old, dataclasses.replace(E.FULL, goal_relative=True))
    md = E.results_markdown({**E.merge_results(g, []), "machine": {"device_kind": "cpu", "platform": "cpu", "devices": 1,
                                                                  "host_cpus": 2, "jax": "x"}})
    assert "relative to the goal (goal-relative)" in md
    with pytest.raises(ValueError, match="--goal-relative must be True or False"):
        dataclasses.replace(E.FULL, goal_relative=1)
    # the physics' Newton cap: every cell, recorded, read back, said in the settings line, validated
    n8 = dataclasses.replace(st, solver_iterations=8)
    assert E.settings_from_dict(E.settings_to_dict(n8)) == n8 and not E.same_settings(E.settings_to_dict(n8), st)
    assert E.same_settings(old, E.FULL)  # a results file from before the setting: the scenes' own cap
    md = E.results_markdown({**E.merge_results(n8, []), "machine": {"device_kind": "cpu", "platform": "cpu", "devices": 1,
                                                                   "host_cpus": 2, "jax": "x"}})
    assert "physics Newton solver capped at 8 iterations per step (the scenes' own: 6)" in md
    assert "Newton solver capped" not in E.results_markdown({**E.merge_results(st, []), "machine": {
        "device_kind": "cpu", "platform": "cpu", "devices": 1, "host_cpus": 2, "jax": "x"}})
    for bad in (0, -3, 2.5, True, 101):
        with pytest.raises(ValueError, match="--solver-iterations must be an integer from 1 to 100"):
            dataclasses.replace(E.FULL, solver_iterations=bad)
    # runaway-sample rejection: recorded, read back, said in the settings line, validated
    r10 = dataclasses.replace(st, reject_outliers=10.0)
    assert E.settings_from_dict(E.settings_to_dict(r10)) == r10 and not E.same_settings(E.settings_to_dict(r10), st)
    assert E.same_settings(old, E.FULL)
    md = E.results_markdown({**E.merge_results(r10, []), "machine": {"device_kind": "cpu", "platform": "cpu", "devices": 1,
                                                                    "host_cpus": 2, "jax": "x"}})
    assert "training samples costing over 10x their iteration's median left out" in md
    for bad in (1.0, -2, "x", float("inf")):
        with pytest.raises(ValueError, match="--reject-outliers must be"):
            dataclasses.replace(E.FULL, reject_outliers=bad)


def _fake_results(settings, groups, tag):
    cells = []
    for g in groups:
        table, task, method, policy, conds = g.split(":")
        evals = ("nn", "lg") if (table == "table2" and policy == "nn") else (policy,)
        cells += [{"table": table, "task": task, "method": method, "policy": p, "conditions": int(conds),
                   "group": g, "tag": tag} for p in evals]
    return {"format": E.RESULTS_FORMAT, "settings": json.loads(json.dumps(dataclasses.asdict(settings))),
            "machine": {"device_kind": tag}, "started": f"2026-12-1{tag}T00:00:00+00:00", "cells": cells}


def test_merge_results_orders_cells_and_rejects_foreign_parts():
    st = dataclasses.replace(E.FULL, tasks=("peg",), methods=("kinematic", "opspace"), beyond=False)
    a = _fake_results(st, ["table2:gear:opspace:nn:1", "table1:peg:opspace:lg:1"], "1")
    b = _fake_results(st, ["table1:peg:opspace:lg:1", "table1:peg:kinematic:lg:1"], "2")
    m = E.merge_results(st, [a, b], total_s=12.5, workers=3)
    assert [(c["group"], c["policy"], c["tag"]) for c in m["cells"]] == [
        ("table1:peg:kinematic:lg:1", "lg", "2"), ("table1:peg:opspace:lg:1", "lg", "1"),  # first part wins
        ("table2:gear:opspace:nn:1", "nn", "1"), ("table2:gear:opspace:nn:1", "lg", "1")]
    assert m["total_s"] == 12.5 and m["workers"] == 3 and m["started"].startswith("2026-12-11")
    assert m["machine"] == {"device_kind": "1"} and m["settings"] == a["settings"]
    other = _fake_results(dataclasses.replace(st, trials=7), ["table1:peg:opspace:lg:1"], "3")
    with pytest.raises(ValueError, match="part 1 was run with other settings.*trials"):
        E.merge_results(st, [a, other])
    with pytest.raises(ValueError, match="part 0: not a vicjax experiments results"):
        E.merge_results(st, [{"format": "x"}])


def test_moved_condition_moves_only_the_plate():
    from vicjax.sim import Condition

    nominal = Condition(jnp.zeros(3), jnp.arange(7.0), jnp.arange(7.0) + 1, jnp.arange(9.0))
    job = SimpleNamespace(config={"task": "gear"})
    moved = E.moved_condition(job, nominal, [0.03, -0.04, 0.0])
    np.testing.assert_allclose(moved.plate_offset, [0.03, -0.04, 0.0], rtol=1e-6)
    for f in ("q0", "q_star", "points_target"):  # the controller is not told where the base went
        np.testing.assert_array_equal(getattr(moved, f), getattr(nominal, f))


class _FakeState(NamedTuple):
    conditions: jnp.ndarray  # [S, M, 3]


class _FakeEnv:
    """Success = a coin flip drawn from the trial key (ignores the policy): isolates the key bookkeeping."""

    def rollout(self, policy_fn, params, key, n, cond, noise_scale=1.0):
        assert n == 1 and noise_scale == 0.0
        return SimpleNamespace(success=(jax.random.uniform(key, (1,)) < 0.5) & (policy_fn(params) > -1))


def test_evaluator_trials_distinct_across_seeds_and_paired_across_policies():
    S, trials = 4, 40
    job = SimpleNamespace(config={"task": "linear"}, env=_FakeEnv(),
                          policy=lambda st, which: ((lambda p: p), jnp.zeros(())), retarget=lambda p, c: p)
    state = _FakeState(jnp.zeros((S, 1, 3)))
    ev = E.make_evaluator(job, state, "lg", trials)
    a = ev(0.0, 1000)
    assert a.shape == (S,) and np.all((0 <= a) & (a <= trials))
    assert len(set(a.tolist())) > 1  # seeds see different trials (same plan, other outcomes)
    np.testing.assert_array_equal(E.make_evaluator(job, state, "nn", trials)(0.0, 1000), a)  # paired
    assert not np.array_equal(ev(0.0, 1001), a)


def test_evaluator_tells_the_controller_only_when_asked():
    """``tell_controller=True`` builds every trial's condition with ``job.eval_condition(..., True)``
    (IK re-solved for the moved plate), at the offset's distance in a horizontal direction;
    the default goes through ``moved_condition`` and never calls it."""
    S, trials, off = 2, 6, 0.02
    calls = []

    def eval_condition(state, o, tell_controller=False):
        calls.append((np.asarray(o), tell_controller))
        return jnp.asarray(state.conditions[0] - jnp.asarray(o, jnp.float32))

    job = SimpleNamespace(config={"task": "linear"}, env=_FakeEnv(), eval_condition=eval_condition,
                          policy=lambda st, which: ((lambda p: p), jnp.zeros(())), retarget=lambda p, c: p)
    state = _FakeState(jnp.zeros((S, 1, 3)))
    E.make_evaluator(job, state, "lg", trials)(off, 1000)
    assert calls == []
    told = E.make_evaluator(job, state, "lg", trials, tell_controller=True)(off, 1000)
    assert told.shape == (S,) and len(calls) == S * trials and all(t for _, t in calls)
    offs = np.stack([o for o, _ in calls])
    np.testing.assert_allclose(np.linalg.norm(offs, axis=1), off, rtol=1e-6)
    np.testing.assert_array_equal(offs[:, 2], 0.0)
    assert len({tuple(np.round(o, 9)) for o in offs}) == S * trials  # a direction per trial
    with pytest.raises(ValueError, match="table2_tell_controller|bool"):
        E.Settings(table2_tell_controller="yes")


def test_evaluators_of_a_cell_share_trials_and_compile_once():
    """The rows of a cell (``run_cell``'s evaluators of one trained state) share an
    ``inputs_cache``: a told trial's IK is solved once per ``(offset, seed)`` for all rows,
    the results are those of evaluators without the cache, and each evaluator compiles once
    (ahead of time, in threads beside the other rows) for every offset and seed."""
    import concurrent.futures

    S, trials, off = 2, 6, 0.02
    calls = []

    def eval_condition(state, o, tell_controller=False):
        calls.append(tell_controller)
        return jnp.asarray(state.conditions[0] - jnp.asarray(o, jnp.float32))

    job = SimpleNamespace(config={"task": "linear"}, env=_FakeEnv(), eval_condition=eval_condition,
                          policy=lambda st, which: ((lambda p: p), jnp.zeros(())), retarget=lambda p, c: p)
    state = _FakeState(jnp.zeros((S, 1, 3)))
    alone = [E.make_evaluator(job, state, w, trials, tell_controller=True)(off, 1000) for w in ("lg", "nn")]
    assert len(calls) == 2 * S * trials
    calls.clear()
    cache = {}
    evs = [E.make_evaluator(job, state, w, trials, tell_controller=True, inputs_cache=cache) for w in ("lg", "nn")]
    evs[0].inputs(off, 1000)
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        exes = list(pool.map(lambda ev: ev.compile(off, 1000), evs))
    shared = [ev(off, 1000) for ev in evs]
    assert len(calls) == S * trials and len(cache) == 1  # one IK per trial for both rows
    for a, b in zip(alone, shared):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(evs[0](0.0, 1001), evs[1](0.0, 1001))  # other trials: the same program
    assert len(cache) == 2 and all(ev.compile() is exe for ev, exe in zip(evs, exes))


# ------------------------------------------------------------------ the runner end to end (linear test system)

# the linear runs keep the cost's default action weight (REDUCED's 1e-4 is for peg), written out so that
# the --reduced command line below can name it
LINEAR = dataclasses.replace(E.REDUCED, tasks=("linear",), methods=("kinematic", "opspace"), seeds=2, trials=5,
                             iterations=2, action_weight=1e-3, search=None)


@pytest.fixture(scope="module")
def linear_results():
    lines = []
    res = E.run_experiments(LINEAR, progress=lines.append)
    return res, lines


def test_runner_bookkeeping(linear_results, tmp_path):
    res, lines = linear_results
    cells = res["cells"]
    assert [(c["table"], c["task"], c["method"]) for c in cells] == [("table1", "linear", "kinematic"),
                                                                     ("table1", "linear", "opspace")]
    for c in cells:
        e = c["eval"]["0"]
        assert c["seeds"] == [0, 1] and c["trials_per_seed"] == 5
        assert [p["trials"] for p in e["per_seed"]] == [5, 5] and e["trials"] == 10
        assert e["successes"] == sum(p["successes"] for p in e["per_seed"])
        assert e["ci95"][0] <= e["success_rate"] <= e["ci95"][1]
        assert c["wall_s"] >= c["eval_s"] > 0 and c["machine"] == res["machine"]["device_kind"]
    # the versions and the CPU that a simulated figure depends on are recorded and shown
    mach = res["machine"]
    assert mach["mujoco"] == mujoco.__version__ and mach["jax"] == jax.__version__ and isinstance(mach["cpu"], str)
    assert mach["xla_flags"] == os.environ.get("XLA_FLAGS", "")  # e.g. whether GPU kernels were deterministic
    head = E.results_markdown(res).splitlines()[0]
    assert f"JAX {jax.__version__}, MuJoCo {mujoco.__version__};" in head and (not mach["cpu"] or mach["cpu"] in head)
    kin, ours = cells
    assert kin["iterations_run"] == [0, 0] and kin["history"] == [[], []]
    assert all(1 <= n <= 2 for n in ours["iterations_run"])
    for s in range(2):
        h = ours["history"][s]
        assert len(h) == ours["iterations_run"][s]
        assert (ours["first_success"][s], ours["converged"][s]) == E.convergence(
            [x["success"] for x in h], [x["cost"] for x in h], LINEAR.rel_cost_tol, LINEAR.window)
    assert ours["history"][0][-1]["cost"] < ours["history"][0][0]["cost"]  # it trained
    assert any("iteration 1" in ln for ln in lines)
    # JSON round trip and the tables
    E.write_results(res, tmp_path)
    back = E.load_results(tmp_path / "results.json")
    assert back["cells"][1]["eval"]["0"]["successes"] == ours["eval"]["0"]["successes"]
    md = (tmp_path / "results.md").read_text()
    assert "`linear` (test system)" in md and "paper 5/5" in md and "not run" in md
    doc = E.results_document([("reduced", back, "note"), ("full GPU", None, "")])
    assert "## §1 reduced" in doc and "## §2 full GPU" in doc and "note" in doc and "## Summary" in doc
    assert "benchmarks/FINDINGS.md" in doc


def test_select_best_keeps_the_state_that_was_rolled_out_at_the_best_iteration():
    """``select="best"``: each seed's returned state is the one before its best iteration (whose
    local controllers made that iteration's samples), the same as a run stopped just before it."""
    from vicjax import jobs

    settings = dataclasses.replace(LINEAR, methods=("opspace",), iterations=3, rel_cost_tol=0.0, select="best")
    job = jobs.build_job(E.cell_config(settings, "linear", "opspace", "lg"))
    best = E.train_seeds(job, settings)
    last = E.train_seeds(job, dataclasses.replace(settings, select="last"))
    assert best["history"] == last["history"] and last["selected"] == [None, None]
    for s in range(2):
        h = best["history"][s]
        assert best["selected"][s] == E.best_iteration([x["success"] for x in h], [x["cost"] for x in h]) + 1
    for j in sorted(set(best["selected"])):  # the run stopped after j - 1 iterations
        short = E.train_seeds(job, dataclasses.replace(settings, iterations=j - 1, select="last"))
        for s in [s for s in range(2) if best["selected"][s] == j]:
            a, b = (jax.tree.map(lambda x: np.asarray(x[s]), t["state"].local) for t in (best, short))
            jax.tree.map(np.testing.assert_array_equal, a, b)
    # "last" evaluates the controllers of the final update, which were never rolled out
    for s in range(2):
        assert not np.array_equal(np.asarray(best["state"].local.K[s]), np.asarray(last["state"].local.K[s]))


def test_select_best_keeps_an_earlier_state_when_later_iterations_are_worse():
    """A scripted job (no physics): success 0.5, 1, 0.75, 1, 1 at costs 0.9, 0.6, 0.3, 0.5, 0.7:
    the best iteration is the 4th, whose samples came from the state after 3 updates."""
    succ = jnp.asarray([0.5, 1.0, 0.75, 1.0, 1.0])
    cost = jnp.asarray([0.9, 0.6, 0.3, 0.5, 0.7])

    def step(state, key):
        i = state["i"]
        return {"i": i + 1}, {"cost_mean": cost[i], "success_rate": succ[i]}

    job = SimpleNamespace(init=lambda key: {"i": jnp.asarray(0)}, step=step)
    settings = dataclasses.replace(LINEAR, iterations=5, rel_cost_tol=0.0, select="best")
    best = E.train_seeds(job, settings)
    assert best["selected"] == [4, 4] and np.asarray(best["state"]["i"]).tolist() == [3, 3]
    last = E.train_seeds(job, dataclasses.replace(settings, select="last"))
    assert last["selected"] == [None, None] and np.asarray(last["state"]["i"]).tolist() == [5, 5]
    # a job that trains a network: the first iteration (an untrained network) is never selected
    first = jnp.asarray([1.0, 0.5, 0.75, 0.75, 0.5])
    net = SimpleNamespace(init=job.init, has_network=True,
                          step=lambda st, k: ({"i": st["i"] + 1}, {"cost_mean": cost[st["i"]], "success_rate": first[st["i"]]}))
    picked = E.train_seeds(net, settings)
    assert picked["selected"] == [3, 3] and np.asarray(picked["state"]["i"]).tolist() == [2, 2]
    assert E.train_seeds(SimpleNamespace(init=job.init, step=net.step), settings)["selected"] == [1, 1]


def test_runner_resumes_finished_cells(linear_results):
    res, _ = linear_results
    lines = []
    again = E.run_experiments(LINEAR, progress=lines.append, previous=json.loads(json.dumps(res)))
    assert sum("done earlier, kept" in ln for ln in lines) == 2
    assert [c["eval"]["0"]["successes"] for c in again["cells"]] == [c["eval"]["0"]["successes"] for c in res["cells"]]


def test_parallel_workers_give_the_in_process_results(linear_results, tmp_path):
    """``benchmarks/experiments.py --workers 2``: one process per cell, merged results equal to
    the in-process run of the same settings (same seeds, same machine), then a resume."""
    import subprocess
    import sys
    from pathlib import Path

    res, _ = linear_results
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "experiments.py"
    cmd = [sys.executable, str(script), "--reduced", "--tasks", "linear", "--trials", str(LINEAR.trials),
           "--iterations", str(LINEAR.iterations), "--action-weight", str(LINEAR.action_weight), "--search", "off",
           "--workers", "2",
           "--out", str(tmp_path)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "2 cells in up to 2 worker processes" in p.stdout and p.stdout.count("finished table1:linear:") == 2
    par = E.load_results(tmp_path / "results.json")
    assert par["workers"] == 2 and par["total_s"] > 0 and par["settings"] == json.loads(
        json.dumps(dataclasses.asdict(LINEAR)))
    assert [c["group"] for c in par["cells"]] == [c["group"] for c in res["cells"]]
    for a, b in zip(par["cells"], res["cells"]):
        assert a["eval"]["0"]["per_seed"] == b["eval"]["0"]["per_seed"]
        assert a["iterations_run"] == b["iterations_run"]
        for ha, hb in zip(a["history"], b["history"]):
            assert [x["cost"] for x in ha] == pytest.approx([x["cost"] for x in hb], rel=1e-4)
    for key in ("table1_linear_kinematic_lg_1", "table1_linear_opspace_lg_1"):
        assert (tmp_path / "cells" / key / "log.txt").stat().st_size > 0
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "0 cells in up to 2 worker processes" in again.stdout
    assert again.stdout.count("done earlier, kept") == 2
    bad = subprocess.run(cmd[:-4] + ["--workers", "2"], capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "--workers needs --out" in bad.stderr
    # a worker that fails (here: a corrupt results file in its folder) is reported with its log; the others land
    out2 = tmp_path / "second"
    (out2 / "cells" / "table1_linear_kinematic_lg_1").mkdir(parents=True)
    (out2 / "cells" / "table1_linear_kinematic_lg_1" / "results.json").write_text('{"format": ')
    p2 = subprocess.run(cmd[:-1] + [str(out2)], capture_output=True, text=True, timeout=600)
    assert p2.returncode != 0 and "1 cell(s) failed: table1:linear:kinematic:lg:1" in p2.stderr
    assert "FAILED table1:linear:kinematic:lg:1" in p2.stdout and "cannot resume from" in p2.stdout
    kept = E.load_results(out2 / "results.json")
    assert [c["group"] for c in kept["cells"]] == ["table1:linear:opspace:lg:1"]
    assert kept["cells"][0]["eval"]["0"]["per_seed"] == res["cells"][1]["eval"]["0"]["per_seed"]


def test_results_md_command_reads_every_run_it_names(tmp_path):
    """benchmarks/regenerate_results_md.sh names the stored runs RESULTS.md is made of: every one
    exists and loads as a results file, and the command writes one section per run, each run's
    machine line included, with a summary that measures every Table I cell."""
    import os
    import re
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    script = root / "benchmarks" / "regenerate_results_md.sh"
    names = re.findall(r"=\$r/([^\s\"]+)\"", script.read_text())
    assert len(names) >= 10, "the script names too few runs"
    assert len(set(names)) == len(names), "a run is named twice"
    loaded = [E.load_results(root / "benchmarks" / "results" / n) for n in names]
    out = tmp_path / "RESULTS.md"
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    p = subprocess.run(["bash", str(script), str(out)], cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    doc = out.read_text()
    assert len(re.findall(r"^## §\d+ ", doc, flags=re.M)) == len(names)
    for res in loaded:
        assert f"started {res['started']}" in doc
    summary = doc[doc.index("**Table I**"):doc.index("**Table II**")]
    assert summary.count("paper ") == len(E.TABLE1_METHODS) * len(E.TABLE1_TASKS)
    # every cell is measured
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ")[1:] for line in summary.splitlines()
            if line.startswith("| ") and not line.startswith("| method")}
    gaps = {(m, t) for m, cells in rows.items() for t, c in zip(E.TABLE1_TASKS, cells) if "not measured" in c}
    assert gaps == set(), gaps


def _summary_results(settings, cells, seed=0):
    """A results dict with the given ``(table, task, method, policy, {offset: (k, n)})`` cells."""
    out = []
    for table, task, method, policy, evals in cells:
        out.append({"table": table, "task": task, "method": method, "policy": policy,
                    "conditions": settings.beyond_conditions if table == "beyond" else 1,
                    "eval": {f"{o:g}": E.pooled([{"successes": k, "trials": n}]) for o, (k, n) in evals.items()},
                    "first_success": [1], "converged": [None], "train_s": 1.0, "eval_s": 1.0, "wall_s": 2.0})
    st = json.loads(json.dumps(dataclasses.asdict(dataclasses.replace(settings, seed=seed))))
    return {"format": E.RESULTS_FORMAT, "settings": st, "machine": {"device_kind": "cpu", "platform": "cpu",
            "devices": 1, "host_cpus": 2, "jax": "x"}, "cells": out}


def test_results_summary_takes_the_first_section_of_a_cell_pools_seeds_and_skips_variants():
    from vicjax.stats import proportion_ci

    new = _summary_results(E.FULL, [("table1", "peg", "opspace", "lg", {0.0: (9, 10)}),
                                    ("beyond", "gear", "opspace", "nn", {0.0: (3, 4), 0.1: (1, 4)})], seed=0)
    again = _summary_results(E.FULL, [("beyond", "gear", "opspace", "nn", {0.0: (4, 4), 0.1: (2, 4)})], seed=2)
    variant = _summary_results(E.FULL, [("table1", "gear", "opspace", "lg", {0.0: (1, 10)})])
    old = _summary_results(E.FULL, [("table1", "peg", "opspace", "lg", {0.0: (2, 10)}),
                                    ("table1", "gear", "opspace", "lg", {0.0: (7, 10)}),
                                    ("table2", "gear", "opspace", "nn", {0.0: (5, 5), 0.01: (3, 5)})])
    sections = [("new", new, ""), ("new, seeds 2-3", again, "", "pool"), ("a variant", variant, "", "variant"),
                ("missing", None, "(not found)"), ("old", old, "")]
    md = E.results_summary(sections)
    rows = {ln.split(" | ")[0].strip("| "): ln for ln in md.splitlines() if ln.startswith("| ")}
    ours = rows[E.METHOD_LABELS["opspace"]].split(" | ")
    assert ours[1].startswith("90% ") and ours[1].endswith("(9/10) §1; paper 5/5")  # the first section's, not §5's 2/10
    assert "(7/10) §5" in ours[2] and "(1/10)" not in md  # the variant is left out, the older section fills in
    assert "not measured; paper 2/5" in ours[3]
    lo, hi = proportion_ci(3, 8)
    assert f"38% [{100 * lo:.0f}, {100 * hi:.0f}] (3/8) §1+2" in md and "(7/8) §1+2" in md  # pooled over seeds
    t2 = [ln for ln in md.splitlines() if ln.startswith(f"| {E.POLICY_LABELS['nn']} | not told")][0]
    assert "(5/5) §5" in t2 and "(3/5) §5; paper 9/10" in t2
    assert "left out" in md and "(§3)" in md
    doc = E.results_document(sections)
    assert doc.index("## Summary") < doc.index("## §1 new") < doc.index("## §3 a variant") < doc.index("## §5 old")
    # a pooled section must repeat the previous one's protocol with another seed
    with pytest.raises(ValueError, match="settings differ in action_weight"):
        E.results_summary([("a", new, ""), ("b", _summary_results(dataclasses.replace(E.FULL, action_weight=1e-4),
                                                                  [], seed=2), "", "pool")])
    with pytest.raises(ValueError, match="same seed"):
        E.results_summary([("a", new, ""), ("b", new, "", "pool")])
    with pytest.raises(ValueError, match="no results"):
        E.results_summary([("a", None, ""), ("b", new, "", "pool")])
    with pytest.raises(ValueError, match="role must be one of"):
        E.results_summary([("a", new, "", "extra")])
    # told sections with goal-relative controllers get rows of their own (Table II and beyond); the
    # goal-relative rows appear only where measured, the not-told ones always
    told = dataclasses.replace(E.FULL, table2_tell_controller=True)
    rel = _summary_results(dataclasses.replace(told, goal_relative=True),
                           [("table2", "gear", "opspace", "nn", {0.0: (4, 4), 0.01: (4, 4)}),
                            ("beyond", "gear", "opspace", "nn", {0.0: (2, 2), 0.1: (1, 2)})])
    ab = _summary_results(told, [("table2", "gear", "opspace", "nn", {0.01: (1, 4)}),
                                 ("beyond", "gear", "opspace", "nn", {0.1: (0, 2)})])
    md = E.results_summary([("rel", rel, ""), ("abs", ab, "")])
    line = lambda start: [ln for ln in md.splitlines() if ln.startswith(start)]  # noqa: E731
    nn = f"| {E.POLICY_LABELS['nn']} | "
    assert "(4/4) §1; paper 9/10" in line(nn + "told, goal-relative |")[0]
    assert "(1/4) §2; paper 9/10" in line(nn + "told |")[0]
    assert len(line(nn + "told, goal-relative |")) == 2  # Table II and beyond
    assert "(0/2) §2" in line(nn + "told |")[1] and "(1/2) §1" in line(nn + "told, goal-relative |")[1]
    assert "goal-relative" not in E.results_summary([("abs", ab, "")])


def test_results_markdown_leaves_out_tables_a_run_did_not_plan():
    st = dataclasses.replace(E.FULL, tasks=("peg",), methods=("opspace",), table2=False, beyond=False)
    md = E.results_markdown(_summary_results(st, [("table1", "peg", "opspace", "lg", {0.0: (9, 10)})]))
    assert "**Table I**" in md and "(Table II and beyond the paper: not in these settings.)" in md
    assert "**Table II**" not in md and "**Beyond the paper**" not in md
    st = dataclasses.replace(E.FULL, tasks=(), methods=(), table2=False, beyond=True)
    md = E.results_markdown(_summary_results(st, [("beyond", "gear", "opspace", "nn", {0.0: (1, 2)})]))
    assert "(Table I: not in these settings.)" in md and "**Beyond the paper**" in md and "**Table II**" not in md


def test_results_markdown_lists_runaway_iterations_per_seed():
    """The per-cell tables' runaways column: the 1-based iterations that
    ``vicjax.stats.runaway_iterations`` flags in each seed's training history."""
    res = _summary_results(E.FULL, [("table1", "gear", "opspace", "lg", {0.0: (9, 10)}),
                                    ("table2", "gear", "opspace", "nn", {0.0: (5, 5)}),
                                    ("beyond", "gear", "opspace", "nn", {0.0: (3, 4)})])
    costs = [[0.4, 0.35, 0.36, 0.34], [0.76, 0.37, 0.41, 180.3], [0.4, 0.5, 51.0, 0.3]]
    for c in res["cells"]:
        c["history"] = [[{"cost": x, "success": 1.0} for x in seed] for seed in costs]
    md = E.results_markdown(res)
    assert md.count("runaways: the iterations whose samples cost over 10 times") == 3
    rows = [line for line in md.splitlines() if "| -/4/3 |" in line]
    assert len(rows) == 3 and rows[0].startswith("| opspace | gear |"), md
    assert E._fmt_runaways({"history": [[{"cost": 0.4, "success": 1.0}] * 5]}) == "-" and E._fmt_runaways({}) == "-"


def test_experiments_script_takes_the_job_options_of_the_config_tree():
    """``benchmarks/experiments.py`` has one flag per job option of ``vicjax.config`` (its help
    text from the tree) and turns them into ``Settings``; ``off`` clears an optional choice."""
    from vicjax import config as C

    script = load_benchmark("experiments", "experiments_script")
    st = script.settings_from(script.parse(["--reduced", "--seeds", "3", "--search", "off", "--action-limit", "20", "2",
                                            "--reject-outliers", "10", "--goal-relative", "--trials", "4"]))
    assert (st.seeds, st.search, st.action_limit, st.reject_outliers, st.goal_relative, st.trials) == (
        3, None, (20.0, 2.0), 10.0, True, 4)
    assert (st.action_weight, st.iterations) == (E.REDUCED.action_weight, E.REDUCED.iterations)  # the base's
    assert script.settings_from(script.parse([])) == script.settings_from(script.parse(["--full"])) == E.FULL
    with pytest.raises(SystemExit):
        script.parse(["--full", "--reduced"])
    import argparse

    parser = argparse.ArgumentParser()
    script._add_job_options(parser)
    flags = {a.dest: a for a in parser._actions if a.dest != "help"}
    assert sorted(flags) == sorted(E.job_options(E.FULL)) == sorted(set(C.OPTIONS) - set(E.CELL_AXES))
    assert all(flags[k].help == C.option_help(k) for k in flags)
    with pytest.raises(SystemExit):
        script.parse(["--search", "spiral"])
