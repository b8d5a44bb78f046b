"""vicjax-train / vicjax-eval / vicjax-render: options, errors, kill -9 and --resume, outputs.

The reliability test runs the real command line in a subprocess on the cheapest real job
(task ``linear``, the point-mass test system, local controllers only), kills it with
SIGKILL mid-run, resumes it, and compares with an uninterrupted run of the same seed.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from _scripts import load_benchmark
from vicjax import cli
from vicjax import config as C, rundir, stats

ROOT = Path(__file__).resolve().parents[1]

JOB = ["--task", "linear", "--policy", "lg", "--iterations", "6", "--seed", "3", "--no-progress", "--no-plots"]


# XLA:CPU's multi-threaded Eigen pool can deadlock on 2 cores (two batched LAPACK custom calls
# each waiting for the other's pool thread); single-threaded Eigen costs nothing at this size and keeps the subprocess runs reliable.
SUBPROCESS_ENV = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()}


def _cli(entry: str, args: list[str], **kw) -> subprocess.Popen:
    code = f"from vicjax.cli import {entry}; {entry}()"
    return subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=SUBPROCESS_ENV, **kw)


def _run(entry: str, args: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    p = _cli(entry, args)
    out, err = p.communicate(timeout=timeout)
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


def _strip(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


REFERENCE_STDOUT = {}


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    """An uninterrupted run of JOB (subprocess); its standard output in ``REFERENCE_STDOUT[out]``."""
    out = tmp_path_factory.mktemp("cli") / "ref"
    p = _run("train_main", [*JOB, "--out", str(out)])
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.strip().splitlines()[-1] == f"results in {out}"
    REFERENCE_STDOUT[out] = p.stdout
    return out


# --------------------------------------------------------------------------- options and errors


@pytest.mark.parametrize(
    "main,options",
    [
        (cli.train_main, ["--task", "--method", "--policy", "--iterations", "--rollouts", "--seed", "--seeds",
                          "--conditions", "--action-weight", "--action-ref", "--out", "--resume", "--force", "kinematic", "opspace-ft", "nn-ft-first",
                          "peg", "gear", "square", "mesh"]),
        (cli.eval_main, ["DIR", "--trials", "--base-offset", "--direction", "--tell-controller", "--policy",
                         "--protocol", "--video", "success_rate", "controller is not told"]),
        (cli.render_main, ["DIR", "--policy", "--output", "MUJOCO_GL"]),
    ],
)
def test_help_explains_every_option(main, options, capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for opt in options:
        assert opt in text, opt


def test_unknown_option_and_bad_values(capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        cli.train_main(["--itterations", "3"])
    assert e.value.code == 2 and "--itterations" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli.train_main(["--method", "magic"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        cli.train_main(["--task", "linear", "--method", "torque", "--out", str(tmp_path / "x")])
    assert e.value.code == 1 and "--method opspace or kinematic" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli.train_main(["--task", "linear", "--rollouts", "1", "--out", str(tmp_path / "x")])
    assert e.value.code == 1 and "--rollouts must be >= 2" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_action_weight_reaches_the_cost_and_loads_back(tmp_path, capsys):
    from vicjax import jobs
    from vicjax.cost import CostConfig

    job = jobs.build_job(C.job_config(task="linear", policy="lg", action_weight=1e-4))
    assert job.mdgps_config.cost.action_weight == 1e-4
    assert job.config["resolved"]["mdgps"]["cost"]["action_weight"] == 1e-4
    assert jobs.job_from_config(job.config).mdgps_config.cost.action_weight == 1e-4
    default = jobs.build_job(C.job_config(task="linear", policy="lg"))
    assert default.mdgps_config.cost.action_weight == CostConfig().action_weight
    assert jobs.job_from_config(default.config).mdgps_config == default.mdgps_config
    with pytest.raises(ValueError, match="--action-weight must be a finite number >= 0"):
        jobs.build_job(C.job_config(task="linear", action_weight=-1.0))
    with pytest.raises(SystemExit) as e:
        cli.train_main(["--task", "linear", "--action-weight", "nan", "--out", str(tmp_path / "x")])
    assert e.value.code == 1 and "--action-weight must be a finite number >= 0" in capsys.readouterr().err
    # what the penalty is measured from: recorded, read back, validated
    pre = jobs.build_job(C.job_config(task="linear", policy="lg", action_ref="init"))
    assert pre.mdgps_config.cost.action_ref == "init" and pre.config["resolved"]["mdgps"]["cost"]["action_ref"] == "init"
    assert jobs.job_from_config(pre.config).mdgps_config == pre.mdgps_config
    assert default.mdgps_config.cost.action_ref == CostConfig().action_ref == "zero"
    import copy

    older = copy.deepcopy(default.config)  # a run of a version without the setting is refused
    del older["resolved"]["mdgps"]["cost"]["action_ref"]
    del older["resolved"]["mdgps"]["cost"]["points"]
    with pytest.raises(ValueError, match="made by another vicjax version"):
        jobs.job_from_config(older)
    with pytest.raises(ValueError, match="--action-ref must be one of zero, init"):
        jobs.build_job(C.job_config(task="linear", action_ref="preload"))
    with pytest.raises(SystemExit) as e:
        cli.train_main(["--task", "linear", "--action-ref", "preload", "--out", str(tmp_path / "y")])
    assert e.value.code == 2 and "preload" in capsys.readouterr().err  # tyro refuses the choice
    assert not (tmp_path / "x").exists()


def test_cost_points_and_search_options(tmp_path, capsys):
    import copy

    from vicjax import jobs

    axis = jobs.build_job(C.job_config(task="linear", policy="lg", cost_points="axis"))
    assert axis.mdgps_config.cost.points == "axis" and axis.config["resolved"]["mdgps"]["cost"]["points"] == "axis"
    assert jobs.job_from_config(axis.config).mdgps_config == axis.mdgps_config
    with pytest.raises(ValueError, match="--cost-points must be one of plane, axis, got 'yaw'"):
        jobs.build_job(C.job_config(task="linear", cost_points="yaw"))
    with pytest.raises(ValueError, match="--search must be one of twist"):
        jobs.build_job(C.job_config(task="peg", search="spiral"))
    for kw in (dict(task="linear"), dict(task="peg", method="kinematic"), dict(task="peg", method="torque")):
        with pytest.raises(ValueError, match="use it with --method opspace or opspace-ft"):
            jobs.build_job(C.job_config(search="twist", **kw))
    with pytest.raises(SystemExit) as e:
        cli.train_main(["--task", "peg", "--search", "spiral", "--out", str(tmp_path / "s")])
    assert e.value.code == 2 and "spiral" in capsys.readouterr().err  # tyro refuses the choice
    # an MJX job with the search: recorded in the resolved env, read back from there
    job = jobs.build_job(C.job_config(task="peg", policy="lg", search="twist", iterations=1))
    assert job.env.search == "twist" and job.config["resolved"]["env"]["search"] == "twist"
    back = jobs.job_from_config(job.config)
    assert back.env.search == "twist" and back.config == job.config
    older = copy.deepcopy(job.config)  # a run of a version without the setting is refused
    del older["search"]
    with pytest.raises(ValueError, match="lacks the option.*search.*another vicjax version"):
        jobs.job_from_config(older)
    other = copy.deepcopy(job.config)  # the options of one job with the settings another resolved
    other["search"] = None
    with pytest.raises(ValueError, match="another vicjax version.*env.search: 'twist' -> None"):
        jobs.job_from_config(other)
    assert not (tmp_path / "s").exists()


def test_solver_iterations_option(tmp_path, capsys):
    """``--solver-iterations N``: the physics' Newton cap of every rollout, on the host model and
    its MJX copy, recorded in the run's task spec and read back; refused with a message that
    names the option for a bad count or the linear system."""
    import copy

    import tyro

    from vicjax import jobs

    args = tyro.cli(cli.TrainArgs, args=["--solver-iterations", "8"])
    assert args.job.env.solver_iterations == 8 and tyro.cli(cli.TrainArgs, args=[]).job.env.solver_iterations is None
    job = jobs.build_job(C.job_config(task="gear", policy="lg", solver_iterations=args.job.env.solver_iterations, iterations=1))
    assert job.env.task.mj_model.opt.iterations == 8 and int(job.env.task.model.opt.iterations) == 8
    assert job.config["resolved"]["env"]["task_spec"]["solver_iterations"] == 8
    back = jobs.job_from_config(job.config)
    assert back.env.task.mj_model.opt.iterations == 8 and back.config == job.config
    plain = jobs.build_job(C.job_config(task="gear", policy="lg", iterations=1))
    assert plain.env.task.mj_model.opt.iterations == 6 and plain.env.task.spec.solver_iterations == 0
    older = copy.deepcopy(plain.config)  # a run of a version without the setting is refused
    del older["resolved"]["env"]["task_spec"]["solver_iterations"]
    with pytest.raises(ValueError, match="made by another vicjax version"):
        jobs.job_from_config(older)
    for bad in (0, -1, 101, 2.5, True):
        with pytest.raises(ValueError, match="--solver-iterations must be an integer from 1 to 100"):
            jobs.build_job(C.job_config(task="peg", solver_iterations=bad))
    with pytest.raises(ValueError, match="--solver-iterations sets the MuJoCo physics' Newton cap"):
        jobs.build_job(C.job_config(task="linear", solver_iterations=8))
    with pytest.raises(SystemExit) as e:
        cli.train_main(["--task", "peg", "--solver-iterations", "0", "--out", str(tmp_path / "a")])
    assert e.value.code == 1 and "--solver-iterations must be an integer from 1 to 100" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()


def test_reject_outliers_option(tmp_path, capsys):
    """``--reject-outliers F``: MDGPSConfig.outlier_factor, recorded in the run's resolved mdgps
    settings and read back (a run of a version without the option is refused); refused with a
    message naming the option for a bad factor or with --method kinematic; the iteration line
    says how many samples were left out."""
    import copy

    import tyro

    from vicjax import jobs

    args = tyro.cli(cli.TrainArgs, args=["--reject-outliers", "10"])
    assert args.job.algorithm.reject_outliers == 10.0 and tyro.cli(cli.TrainArgs, args=[]).job.algorithm.reject_outliers is None
    job = jobs.build_job(C.job_config(task="linear", reject_outliers=args.job.algorithm.reject_outliers, iterations=1))
    assert job.mdgps_config.outlier_factor == 10.0 and job.config["resolved"]["mdgps"]["outlier_factor"] == 10.0
    back = jobs.job_from_config(job.config)
    assert back.mdgps_config.outlier_factor == 10.0 and back.config == job.config
    plain = jobs.build_job(C.job_config(task="linear", iterations=1))
    assert plain.mdgps_config.outlier_factor == 0.0
    older = copy.deepcopy(plain.config)  # a run of a version without the setting is refused
    del older["resolved"]["mdgps"]["outlier_factor"]
    with pytest.raises(ValueError, match="made by another vicjax version"):
        jobs.job_from_config(older)
    for bad in (1.0, 0.5, -3, float("inf"), "ten"):
        with pytest.raises(ValueError, match="--reject-outliers must be"):
            jobs.build_job(C.job_config(task="linear", reject_outliers=bad))
    with pytest.raises(ValueError, match="--method kinematic learns nothing"):
        jobs.build_job(C.job_config(task="linear", method="kinematic", reject_outliers=10))
    with pytest.raises(SystemExit) as e:
        cli.train_main(["--task", "linear", "--reject-outliers", "1", "--out", str(tmp_path / "a")])
    assert e.value.code == 1 and "--reject-outliers must be 0 (off) or a finite multiple > 1" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    assert cli._rejected_words({"rejected": 0.0}) == "" and cli._rejected_words({}) == ""
    assert cli._rejected_words({"rejected": 1.0}) == ", 1 runaway sample left out"
    assert cli._rejected_words({"rejected": 1.5, "per_seed": {"rejected": [1.0, 2.0]}}) == ", 3 runaway samples left out"


def test_action_limit_option(tmp_path, capsys):
    import copy

    import tyro

    from vicjax import jobs

    args = tyro.cli(cli.TrainArgs, args=["--action-limit", "20", "2"])
    assert args.job.env.action_limit == (20.0, 2.0) and tyro.cli(cli.TrainArgs, args=[]).job.env.action_limit is None
    job = jobs.build_job(C.job_config(task="peg", policy="lg", action_limit=args.job.env.action_limit, iterations=1))
    assert job.env.action_limit == (20.0,) * 3 + (2.0,) * 3
    assert job.config["resolved"]["env"]["action_limit"] == [20.0] * 3 + [2.0] * 3
    back = jobs.job_from_config(job.config)
    assert back.env.action_limit == job.env.action_limit and back.config == job.config
    older = copy.deepcopy(job.config)  # a run of a version without the setting is refused
    del older["resolved"]["env"]["action_limit"]
    with pytest.raises(ValueError, match="made by another vicjax version"):
        jobs.job_from_config(older)
    assert C.resolve_action_limit([50.0], "gear", "torque") == (50.0,) * 7
    assert C.resolve_action_limit(range(1, 7), "mesh", "opspace-ft") == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert C.resolve_action_limit(None, "linear", "kinematic") is None
    for bad, match in (([20.0], "takes 2 numbers \\(force N, moment N m\\) or 6"), ([20.0, 0.0], "positive finite"),
                       ([20.0, float("nan")], "positive finite"), ("big", "list of positive numbers")):
        with pytest.raises(ValueError, match=match):
            jobs.build_job(C.job_config(task="peg", action_limit=bad))
    with pytest.raises(ValueError, match="takes 1 number \\(every joint torque, N m\\) or 7"):
        jobs.build_job(C.job_config(task="peg", method="torque", action_limit=[1.0, 2.0]))
    for kw in (dict(task="linear"), dict(task="peg", method="kinematic")):
        with pytest.raises(ValueError, match="use it with --method opspace, opspace-ft, torque or torque-ft"):
            jobs.build_job(C.job_config(action_limit=[20.0, 2.0], **kw))
    with pytest.raises(SystemExit) as e:
        cli.train_main(["--task", "peg", "--action-limit", "20", "-2", "--out", str(tmp_path / "a")])
    assert e.value.code == 1 and "--action-limit bounds must be positive finite numbers" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()


def test_goal_relative_option(tmp_path, capsys):
    import copy

    import jax
    import jax.numpy as jnp

    from vicjax import jobs
    from vicjax.mdgps import GoalRelative

    job = jobs.build_job(C.job_config(task="linear", policy="lg", goal_relative=True))
    assert job.goal_relative and job.config["resolved"]["mdgps"]["policy"]["goal_relative"] is True
    back = jobs.job_from_config(job.config)
    assert back.goal_relative and back.mdgps_config == job.mdgps_config
    default = jobs.build_job(C.job_config(task="linear", policy="lg"))
    assert not default.goal_relative
    older = copy.deepcopy(default.config)  # a run of a version without the setting is refused
    del older["resolved"]["mdgps"]["policy"]["goal_relative"]
    with pytest.raises(ValueError, match="made by another vicjax version"):
        jobs.job_from_config(older)
    with pytest.raises(ValueError, match="--method kinematic learns none"):
        jobs.build_job(C.job_config(task="linear", method="kinematic", goal_relative=True))
    with pytest.raises(ValueError, match="--goal-relative must be True or False"):
        jobs.build_job(C.job_config(task="linear", goal_relative="yes"))
    # the local controller comes bound to its condition's goal: unchanged there, retargeted per condition
    state = job.init(jax.random.key(0))
    fn, params = job.policy(state, "lg")
    raw_fn, raw = default.policy(default.init(jax.random.key(0)), "lg")
    assert isinstance(params, GoalRelative) and not isinstance(raw, GoalRelative)
    x = jnp.asarray(job.env.x0_mean(job.env.default_condition()))
    eps = jnp.zeros((job.env.dU,))
    np.testing.assert_allclose(np.asarray(fn(params, x, None, 0, eps)), np.asarray(raw_fn(raw, x, None, 0, eps)), rtol=1e-6)
    cond = job.env.default_condition()
    assert job.retarget(raw, cond) is raw
    np.testing.assert_array_equal(np.asarray(job.retarget(params, cond).goal), np.asarray(params.goal))
    with pytest.raises(SystemExit) as e:  # the command line takes it as a flag
        cli.train_main(["--task", "linear", "--method", "kinematic", "--goal-relative", "--out", str(tmp_path / "g")])
    assert e.value.code == 1 and "--method kinematic learns none" in capsys.readouterr().err
    assert not (tmp_path / "g").exists()


def test_refuses_foreign_dir_and_other_run(tmp_path, capsys, reference_run):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "data.csv").write_text("1,2\n")
    with pytest.raises(SystemExit) as e:
        cli.train_main([*JOB, "--out", str(foreign)])
    assert e.value.code == 1 and "holds no vicjax run (found: data.csv)" in capsys.readouterr().err
    before = {p: p.stat().st_mtime_ns for p in reference_run.rglob("*")}
    with pytest.raises(SystemExit) as e:
        cli.train_main([*JOB, "--out", str(reference_run)])
    assert e.value.code == 1 and "already holds a run" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli.train_main([*JOB, "--rollouts", "3", "--out", str(reference_run), "--resume"])
    err = capsys.readouterr().err
    assert e.value.code == 1 and "rollouts: 4 -> 3" in err
    assert before == {p: p.stat().st_mtime_ns for p in reference_run.rglob("*")}  # nothing touched
    with pytest.raises(SystemExit) as e:
        cli.eval_main([str(tmp_path / "nothing")])
    assert e.value.code == 1 and "holds no vicjax run" in capsys.readouterr().err


# --------------------------------------------------------------------------- kill -9 and resume


def test_kill9_then_resume_equals_uninterrupted(tmp_path, reference_run):
    out = tmp_path / "killed"
    p = _cli("train_main", [*JOB, "--out", str(out)])
    metrics = out / "metrics.jsonl"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and p.poll() is None:
        if metrics.exists() and metrics.read_text().count("\n") >= 2:
            break
        time.sleep(0.02)
    assert p.poll() is None, "the run finished before it could be killed: " + p.communicate()[1][-2000:]
    time.sleep(0.05)  # somewhere inside iteration 2 or 3: metrics written, checkpoint pending, or computing
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert p.returncode == -signal.SIGKILL
    lines_at_kill = metrics.read_text().count("\n")
    assert 2 <= lines_at_kill < 6

    r = _run("train_main", [*JOB, "--out", str(out), "--resume"])
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resumed after" in r.stdout
    got, want = rundir.MetricsLog(metrics).read(), rundir.MetricsLog(reference_run / "metrics.jsonl").read()
    assert [row["iteration"] for row in got] == list(range(6))  # never duplicated, never lost
    assert _strip(got) == _strip(want)  # bit-identical metrics
    ck_got, ck_want = rundir.Checkpointer(out / "checkpoints"), rundir.Checkpointer(reference_run / "checkpoints")
    assert ck_got.latest_step() == ck_want.latest_step() == 6
    meta = lambda ck: json.loads((ck.path / "6" / "meta" / "metadata").read_text())  # noqa: E731
    assert meta(ck_got)["digest"] == meta(ck_want)["digest"]  # identical final state


# --------------------------------------------------------------------------- eval, kinematic, corrupt checkpoints


def _last_json(text: str) -> dict:
    return json.loads(text.strip().splitlines()[-1])


def test_eval_prints_json_last(reference_run, capsys):
    cli.eval_main([str(reference_run), "--trials", "8", "--base-offset", "0.01"])
    res = _last_json(capsys.readouterr().out)
    assert res["trials"] == 8 and res["policy"] == "lg" and 0 <= res["successes"] <= 8
    assert res["success_rate"] == res["successes"] / 8
    assert res["ci95"] == list(stats.proportion_ci(res["successes"], 8))
    assert json.loads((reference_run / "eval-lg-1cm.json").read_text()) == res
    with pytest.raises(SystemExit) as e:
        cli.eval_main([str(reference_run), "--policy", "nn"])
    assert e.value.code == 1 and "trained no network" in capsys.readouterr().err


def test_eval_iteration_picks_a_kept_checkpoint(reference_run, capsys):
    """--iteration best evaluates the controllers rolled out at the best training iteration,
    which the run keeps besides the latest --keep (3); --iteration N a kept checkpoint N."""
    rows = rundir.MetricsLog(reference_run / "metrics.jsonl").read()
    (best,) = stats.best_checkpoints(rows)
    kept = rundir.Checkpointer(reference_run / "checkpoints").steps()
    assert kept == sorted({4, 5, 6, best})
    assert f"best iteration  {best} (sample success {rows[best]['success_rate']:.2f})" in REFERENCE_STDOUT[reference_run]
    cli.eval_main([str(reference_run), "--trials", "4", "--iteration", "best"])
    res = _last_json(capsys.readouterr().out)
    assert res["checkpoint"] == best and res["checkpoint_choice"] == "best" and res["iterations_trained"] == 6
    assert json.loads((reference_run / "eval-lg-0cm-best.json").read_text()) == res
    cli.eval_main([str(reference_run), "--trials", "4", "--iteration", str(best)])
    same = _last_json(capsys.readouterr().out)
    assert same["checkpoint"] == best and same["successes"] == res["successes"]
    assert (reference_run / f"eval-lg-0cm-it{best}.json").is_file()
    gone = min(set(range(7)) - set(kept))
    with pytest.raises(SystemExit) as e:
        cli.eval_main([str(reference_run), "--iteration", str(gone)])
    err = capsys.readouterr().err
    assert e.value.code == 1 and f"checkpoints/{gone} is not kept (kept: {kept})" in err
    with pytest.raises(SystemExit) as e:
        cli.eval_main([str(reference_run), "--iteration", "-1"])
    assert e.value.code != 0 and "checkpoint number >= 0" in capsys.readouterr().err


def test_eval_base_offset_does_not_tell_the_controller(reference_run, capsys):
    """vicjax-eval --base-offset builds its conditions with Job.eval_condition, the Table II semantics."""
    cli.eval_main([str(reference_run), "--trials", "4", "--base-offset", "0.02", "--direction", "0.5"])
    res = _last_json(capsys.readouterr().out)
    assert res["controller_told"] is False and res["base_offset_m"] == 0.02 and res["direction_rad"] == 0.5
    cli.eval_main([str(reference_run), "--trials", "4", "--base-offset", "0.02", "--tell-controller"])
    told = _last_json(capsys.readouterr().out)
    assert told["controller_told"] is True
    assert json.loads((reference_run / "eval-lg-2cm-told.json").read_text()) == told
    assert json.loads((reference_run / "eval-lg-2cm.json").read_text())["controller_told"] is False


def test_eval_condition_is_the_experiments_moved_condition():
    """On a real MJX task (no compile: conditions only), the default moves only the plate
    (``vicjax.jobs.moved_condition``, which the Table I/II runner uses too); --tell-controller
    re-solves IK for the moved plate."""
    import jax
    import numpy as np

    from vicjax import jobs, sim

    env = sim.make_env("peg", control="opspace", state="plain")
    job = jobs.Job({"task": "peg"}, env, None, None, None, [])
    nominal = env.default_condition()
    state = jobs.KinematicState(None, jax.tree.map(lambda a: np.asarray(a)[None], nominal), None)  # M = 1
    off = np.array([0.02, -0.01, 0.0])
    moved = job.eval_condition(state, off)
    np.testing.assert_allclose(moved.plate_offset, np.asarray(nominal.plate_offset) + off, atol=1e-7)
    for f in ("q0", "q_star", "points_target"):  # the controller is not told where the plate went
        np.testing.assert_array_equal(getattr(moved, f), getattr(nominal, f))
    jax.tree.map(np.testing.assert_array_equal, moved, jobs.moved_condition(job, nominal, off))  # one function
    told = job.eval_condition(state, off, tell_controller=True)
    np.testing.assert_allclose(told.plate_offset, off, atol=1e-7)
    assert np.max(np.abs(np.asarray(told.q_star) - np.asarray(nominal.q_star))) > 1e-3  # IK for the moved plate
    assert np.max(np.abs(np.asarray(told.points_target) - np.asarray(nominal.points_target))) > 5e-3
    jax.tree.map(np.testing.assert_array_equal, job.eval_condition(state, np.zeros(3)), nominal)
    with pytest.raises(ValueError, match="shape"):
        job.eval_condition(state, [0.01, 0.0])


def test_eval_protocol_overrides_the_runs(reference_run, tmp_path, monkeypatch, capsys):
    """vicjax-eval --protocol evaluates under the other reset protocol (the environment the trials
    run in has it; the JSON and its file name say so); the run's own is the default; the linear
    test system, which has none, refuses it. No rollout: the run is a square job's conditions and
    ``evaluate`` is replaced by a recorder."""
    import jax
    import numpy as np

    from vicjax import jobs, sim

    env = sim.make_env("square", control="opspace", state="plain", protocol="unknown-angle")  # as trained
    nominal = env.default_condition()
    config = {"task": "square", "method": "kinematic", "policy": "lg", "seeds": 1, "protocol": env.protocol}
    job = jobs.Job(config, env, None, None, None, [])
    state = jobs.KinematicState(None, jax.tree.map(lambda a: np.asarray(a)[None], nominal), None)
    run = rundir.RunDir(tmp_path / "square")
    run.path.mkdir()
    monkeypatch.setattr(cli, "_load", lambda prog, d, *how: (run, job, state, 0))
    seen = []

    def record(job, state, **kw):
        seen.append(job.env.protocol)
        return stats.success_summary(np.ones(kw["trials"], bool))

    monkeypatch.setattr(cli, "evaluate", record)
    cli.eval_main([str(run.path), "--trials", "3", "--protocol", "paper"])
    res = _last_json(capsys.readouterr().out)
    assert seen == ["paper"] and env.protocol == "unknown-angle"  # the run's job is left as it was
    assert (res["protocol"], res["trained_protocol"], res["successes"]) == ("paper", "unknown-angle", 3)
    assert json.loads((run.path / "eval-lg-0cm-paper.json").read_text()) == res
    cli.eval_main([str(run.path), "--trials", "3"])
    assert seen[-1] == "unknown-angle" and _last_json(capsys.readouterr().out)["protocol"] == "unknown-angle"
    assert (run.path / "eval-lg-0cm.json").exists()
    monkeypatch.undo()
    with pytest.raises(SystemExit) as e:
        cli.eval_main([str(reference_run), "--protocol", "paper"])
    assert e.value.code == 1 and "has no reset protocol" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.eval_main([str(reference_run), "--protocol", "random"])


def test_kinematic_run_is_evaluable(tmp_path, capsys):
    out = tmp_path / "kin"
    cli.train_main(["--task", "linear", "--method", "kinematic", "--no-progress", "--out", str(out)])
    text = capsys.readouterr().out
    assert "0 iterations" in text and text.strip().splitlines()[-1] == f"results in {out}"
    assert rundir.RunDir(out).read_config()["iterations"] == 0
    assert (out / "plots" / "policy_action.png").exists() and (out / "plots" / "ftdata.png").exists()
    cli.eval_main([str(out), "--trials", "10"])
    res = _last_json(capsys.readouterr().out)
    assert res["trials"] == 10 and res["policy"] == "lg"


def test_corrupt_checkpoint_is_a_clear_error(reference_run, tmp_path, capsys):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(reference_run, bad)
    for f in (bad / "checkpoints" / "6" / "state").rglob("*"):
        if f.is_file() and f.parent.name == "d":
            f.write_bytes(b"\xff" * f.stat().st_size)
    with pytest.raises(SystemExit) as e:
        cli.eval_main([str(bad)])
    err = capsys.readouterr().err
    assert e.value.code == 1 and f"{bad}/checkpoints/6 is corrupt" in err and "delete" in err


# --------------------------------------------------------------------------- rendering


def test_render_writes_mp4_or_says_why(reference_run, tmp_path):
    from vicjax import render

    env = {**SUBPROCESS_ENV, "MUJOCO_GL": "no-such-backend"}
    p = subprocess.run([sys.executable, "-c", "from vicjax.cli import render_main; render_main()", str(reference_run)],
                       env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and "no OpenGL backend can render offscreen here" in p.stderr and "apt install" in p.stderr
    if not any(render.probe_gl_backend(b)[0] for b in render.GL_CANDIDATES):
        pytest.skip("no OpenGL backend on this machine (the clear error was checked)")
    out = tmp_path / "roll.mp4"
    env = {k: v for k, v in SUBPROCESS_ENV.items() if k != "MUJOCO_GL"}
    p = subprocess.run([sys.executable, "-c", "from vicjax.cli import render_main; render_main()", str(reference_run),
                        "--output", str(out), "--width", "160", "--height", "120", "--iteration", "best"],
                       env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    data = out.read_bytes()
    assert data[4:8] == b"ftyp" and len(data) > 2000


def test_cost_breakdown_tool_on_a_run(reference_run, tmp_path, capsys):
    """benchmarks/cost_breakdown.py: the split adds up to the env's own trajectory cost, the
    action part is 1/2 w_u |u|^2 of the same rollouts, and bad requests say what exists."""
    import jax

    from vicjax import jobs
    from vicjax.cost import make_step_cost, trajectory_costs
    from vicjax.mdgps import lg_policy_fn

    tool = load_benchmark("cost_breakdown")
    out = tmp_path / "costs.json"
    rows = tool.main([str(reference_run), "--steps", "6", "--samples", "3", "--noise", "0", "--seed", "5",
                      "--out", str(out)])
    assert [(r["checkpoint"], r["condition"], r["noise"]) for r in rows] == [(6, 0, 0.0)]
    r = rows[0]
    assert json.loads(out.read_text())["rows"][0]["total"] == r["total"]
    assert r["depth_mm"] is None  # the linear system has no rollout_info
    # independent: the same rollouts through the env and vicjax.cost's step cost
    config = rundir.RunDir(reference_run).read_config()
    job = jobs.job_from_config(config)
    ck = rundir.Checkpointer(rundir.RunDir(reference_run).checkpoint_path)
    state, _ = ck.restore(jax.eval_shape(job.init, jax.random.key(0)), 6)
    ck.close()
    env, cfg = job.env, job.mdgps_config
    lg = jax.tree.map(lambda a: a[0], state.local)
    cond = jax.tree.map(lambda a: a[0], state.conditions)
    s = env.rollout(lg_policy_fn, lg, jax.random.key(5), 3, cond, noise_scale=0.0)
    c = np.asarray(trajectory_costs(make_step_cost(cfg.cost, env.target_x, env.point_index, env.T), s.x, s.u), np.float64)
    split = np.asarray(r["running_point"]) + np.asarray(r["final_point"]) + np.asarray(r["action"])
    np.testing.assert_allclose(np.asarray(r["total"]), c.sum(1), rtol=1e-5)
    np.testing.assert_allclose(split, c.sum(1), rtol=1e-5)
    assert cfg.cost.action_ref == "zero"  # the penalty is measured from zero: |u|^2
    act = 0.5 * cfg.cost.action_weight * np.sum(np.asarray(s.u, np.float64) ** 2, axis=(1, 2))
    np.testing.assert_allclose(np.asarray(r["action"]), act, rtol=1e-4)
    assert r["success"] == np.asarray(s.success).tolist()
    for argv, msg in ((["--steps", "1"], r"no checkpoint \[1\].*on disk: \[4, 5, 6\]"),
                      (["--conditions", "2"], "conditions 0..0")):
        with pytest.raises(SystemExit, match=msg):
            tool.main([str(reference_run), *argv])
    # --controllers: the local controllers' summary, against NumPy on the restored state
    (g,) = tool.main([str(reference_run), "--steps", "6", "--controllers"])
    K, cov = np.asarray(state.local.K[0], np.float64), np.asarray(state.local.cov[0], np.float64)
    norms = [np.sqrt(np.sum(K[t] ** 2)) for t in range(env.T)]
    assert g["checkpoint"] == 6 and g["eta"] == pytest.approx(float(state.eta[0]))
    assert g["gain_norm_median"] == pytest.approx(np.median(norms), rel=1e-6) and g["gain_norm_max"] == pytest.approx(max(norms), rel=1e-6)
    np.testing.assert_allclose(g["action_std_max"], np.sqrt([[cov[t, j, j] for j in range(env.dU)] for t in range(env.T)]).max(0), rtol=1e-6)
    n = int(state.buffer.count[0])
    assert 0 < n <= state.buffer.u.shape[1]
    np.testing.assert_allclose(g["buffer_abs_u_max"], np.abs(np.asarray(state.buffer.u[0, :n])).max((0, 1)), rtol=1e-6)
    assert g["network_std"] is None  # an lg run has no network


def test_config_tree_is_the_command_line():
    """Every option of ``vicjax.config.JobConfig`` is a ``vicjax-train`` flag of the same name with
    the tree's help text; ``JobConfig.replace`` / ``job_config`` / ``from_flat`` take the flat
    names and validate, naming the flag."""
    import tyro

    args = tyro.cli(cli.TrainArgs, args=["--task", "linear", "--seeds", "2", "--action-ref", "init", "--out", "x"])
    assert args.job == C.job_config(task="linear", seeds=2, action_ref="init") and str(args.out) == "x"
    assert tyro.cli(cli.TrainArgs, args=[]).job == C.JobConfig()
    for name in C.OPTIONS:
        assert C.option_help(name)
    cfg = C.job_config(task="linear", policy="lg", iterations=2)
    assert C.from_flat(json.loads(json.dumps(C.to_jsonable(cfg.flat())))) == cfg
    assert cfg.replace(seeds=3).train.seeds == 3 and cfg.train.seeds == 1
    with pytest.raises(ValueError, match="unknown job option.*colour"):
        cfg.replace(colour="red")
    with pytest.raises(ValueError, match="lacks the option.*seeds.*another vicjax version"):
        C.from_flat({k: v for k, v in cfg.flat().items() if k != "seeds"})
    for bad, match in ((dict(conditions=0), "--conditions must be >= 1"), (dict(iterations=-1), "--iterations must be >= 0"),
                       (dict(seeds=1.5), "--seeds must be an integer"), (dict(devices=0), "--devices must be >= 1"),
                       (dict(task="pegg"), "--task must be one of")):
        with pytest.raises(ValueError, match=match):
            C.job_config(**bad)


def test_help_lists_every_option_of_the_tree(capsys):
    with pytest.raises(SystemExit):
        cli.train_main(["--help"])
    text = capsys.readouterr().out
    for name in C.OPTIONS:
        assert C.flag(name) in text, name
    assert "--job" not in text  # the tree's flags are unprefixed


def test_help_texts_read_as_prose():
    """An indented field docstring's continuation lines join into one paragraph in --help."""
    from tyro import _strings

    import vicjax.cli  # noqa: F401  (installs the dedenting)

    doc = "Controller the local policies act through: kinematic = the\n    goal; torque-ft = the state augmented by\n    force/torque."
    assert _strings.remove_single_line_breaks(doc) == (
        "Controller the local policies act through: kinematic = the goal; torque-ft = the state augmented by "
        "force/torque.")
