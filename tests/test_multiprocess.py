"""Several JAX processes on one machine train one job as one process does (``vicjax-train --coordinator``).

Two ``vicjax-train`` processes on localhost, each with 2 forced host devices (CPU, gloo
collectives), train ``--task linear --policy lg --seeds 4 --devices 4`` together; one
process with 4 host devices trains the same job as the reference. The seed axis is split
over the 4 devices in both, so the programs are the same and the metrics and the final
state must be bit-identical. Only process 0 writes: process 1 gets its own ``--out`` and
working directory, which must stay absent / empty.

The multi-process run is killed (SIGKILL of process 1) after its first iterations: process 0
must stop with an error within ``--heartbeat-timeout`` instead of waiting, and ``--resume``
with two processes must then end with the reference's numbers. A process 0 that refuses the
run directory stops process 1 with its message; processes started with different job options
all stop; a process 1 killed before the first collective and a killed process 0 stop the other.

Every subprocess has a deadline and is killed when a check fails. The device count of
the CPU backend is fixed when JAX starts, hence the subprocesses.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vicjax import _xla, cli, rundir

ITERATIONS = 8
JOB = ["--task", "linear", "--policy", "lg", "--seeds", "4", "--devices", "4", "--iterations", str(ITERATIONS),
       "--seed", "3", "--no-progress", "--no-plots"]
HEARTBEAT_S = 5
"""``--heartbeat-timeout`` of the multi-process runs (JAX's default is 100 s)."""
DEADLINE_S = 400
"""The most any one subprocess may take (compiling included) before the test kills it and fails."""


def _env(devices: int) -> dict:
    env = dict(os.environ)
    # single-threaded Eigen, as tests/test_cli.py: XLA:CPU's Eigen pool can wedge on 2 cores
    env["XLA_FLAGS"] = _xla.merged_xla_flags(env.get("XLA_FLAGS"),
                                             {"--xla_force_host_platform_device_count": str(devices),
                                              "--xla_cpu_multi_thread_eigen": "false"})
    env["JAX_PLATFORMS"] = "cpu"
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """One ``vicjax-train`` subprocess with its output in files (``name.out``, ``name.err`` in ``logs``)."""

    def __init__(self, name: str, args: list[str], devices: int, cwd: Path, logs: Path):
        cwd.mkdir(parents=True, exist_ok=True)
        self.name, self.out_path, self.err_path = name, logs / f"{name}.out", logs / f"{name}.err"
        self._out, self._err = open(self.out_path, "w"), open(self.err_path, "w")
        self.started = time.monotonic()
        self.popen = subprocess.Popen([sys.executable, "-c", "from vicjax.cli import train_main; train_main()", *args],
                                      stdout=self._out, stderr=self._err, cwd=cwd, env=_env(devices))

    def wait(self, timeout: float = DEADLINE_S) -> int:
        try:
            return self.popen.wait(timeout=max(1.0, self.started + timeout - time.monotonic()))
        except subprocess.TimeoutExpired:
            self.kill()
            pytest.fail(f"{self.name} did not finish within {timeout} s:\n{self.tail()}")

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait()

    def close(self) -> None:
        self.kill()
        self._out.close()
        self._err.close()

    def stdout(self) -> str:
        self._out.flush()
        return self.out_path.read_text()

    def stderr(self) -> str:
        self._err.flush()
        return self.err_path.read_text()

    def tail(self) -> str:
        err = "\n".join(ln for ln in self.stderr().splitlines() if not ln.startswith("[Gloo]"))
        return f"--- {self.name} stdout\n{self.stdout()[-2000:]}\n--- {self.name} stderr\n{err[-4000:]}"


@pytest.fixture
def procs():
    """Processes started by a test; killed (and their files closed) when it ends, pass or fail."""
    started: list[Proc] = []
    yield started
    for p in started:
        p.close()


def _start_pair(procs: list, tmp: Path, tag: str, extra: list[str], heartbeat: int = HEARTBEAT_S,
                extra1: tuple[str, ...] = ()) -> list[Proc]:
    """Processes 0 and 1 of one two-process job; process 1 gets its own --out and working directory
    (and ``extra1`` on top of ``extra``)."""
    port = _free_port()
    pair = []
    for i in (0, 1):
        args = [*JOB, *extra, *(extra1 if i == 1 else ()), "--out", str(tmp / ("run" if i == 0 else f"p1-{tag}-out")),
                "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i),
                "--heartbeat-timeout", str(heartbeat), "--join-timeout", "120"]
        pair.append(Proc(f"{tag}-p{i}", args, 2, tmp / f"cwd-p{i}-{tag}", tmp))
    procs.extend(pair)
    return pair


def _rows(path: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rundir.MetricsLog(path).read()]


def _digest(run: Path, step: int) -> str:
    return json.loads((run / "checkpoints" / str(step) / "meta" / "metadata").read_text())["digest"]


def _wait_for(cond, what: str, timeout: float, watch: list[Proc]) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        for p in watch:
            if p.popen.poll() is not None:
                pytest.fail(f"{p.name} ended (status {p.popen.returncode}) before {what}:\n{p.tail()}")
        if time.monotonic() > deadline:
            pytest.fail(f"no {what} within {timeout} s:\n" + "\n".join(p.tail() for p in watch))
        time.sleep(0.05)


def _kill(victim: Proc, survivor: Proc) -> tuple[int, float]:
    """SIGKILL ``victim``; ``(survivor's exit status, seconds from the kill to its exit)``, waiting at most
    ``HEARTBEAT_S + 60`` s after the kill (counted from the survivor's start, its deadline's base)."""
    os.kill(victim.popen.pid, signal.SIGKILL)
    killed = time.monotonic()
    code = survivor.wait(timeout=time.monotonic() - survivor.started + HEARTBEAT_S + 60)
    return code, time.monotonic() - killed


def test_two_processes_equal_one_kill_resume_and_errors(tmp_path, procs):
    # the reference: one process, 4 host devices
    ref = Proc("reference", [*JOB, "--out", str(tmp_path / "ref")], 4, tmp_path / "cwd-ref", tmp_path)
    procs.append(ref)
    assert ref.wait() == 0, ref.tail()
    want = _rows(tmp_path / "ref" / "metrics.jsonl")
    assert [r["iteration"] for r in want] == list(range(ITERATIONS))

    # two processes of 2 devices; SIGKILL process 1 once iteration 1 is on disk (so checkpoint 1 is too)
    run = tmp_path / "run"
    p0, p1 = _start_pair(procs, tmp_path, "first", [])
    metrics = run / "metrics.jsonl"
    _wait_for(lambda: metrics.exists() and metrics.read_text().count("\n") >= 2, "two metrics lines", DEADLINE_S,
              [p0, p1])
    code, stopped_after = _kill(p1, p0)
    assert code != 0, p0.tail()
    assert stopped_after < HEARTBEAT_S + 60, (stopped_after, p0.tail())
    print(f"process 0 stopped {stopped_after:.1f} s after process 1 was killed")
    err = p0.stderr()
    # a collective with the dead process fails at once (gloo: connection reset), or JAX's heartbeat check ends it
    assert "stopped on the error above" in err or "stopped sending heartbeats" in err, p0.tail()
    done_at_kill = len(rundir.MetricsLog(metrics).read())
    assert 2 <= done_at_kill < ITERATIONS, "the run ended before process 1 could be killed"
    assert rundir.Checkpointer(run / "checkpoints").latest_step() >= 1

    # --resume with two processes: the reference's metrics and final state, bit for bit
    p0, p1 = _start_pair(procs, tmp_path, "resume", ["--resume"])
    assert p0.wait() == 0, p0.tail()
    assert p1.wait() == 0, p1.tail()
    assert "resumed after" in p0.stdout() and "resumed after" in p1.stdout(), p0.tail() + p1.tail()
    got = _rows(metrics)
    assert [r["iteration"] for r in got] == list(range(ITERATIONS))
    assert got == want  # every metric of every seed, exactly
    assert _digest(run, ITERATIONS) == _digest(tmp_path / "ref", ITERATIONS)
    assert json.loads((run / "config.json").read_text())["processes"] == 2
    # process 0 alone wrote: the run directory holds what a one-process run writes; process 1 wrote nothing
    assert sorted(p.name for p in run.iterdir()) == sorted(p.name for p in (tmp_path / "ref").iterdir())
    for tag in ("first", "resume"):
        assert not (tmp_path / f"p1-{tag}-out").exists()
        assert not any((tmp_path / f"cwd-p1-{tag}").iterdir())
    assert "process 0 writes the run directory" in p1.stdout()

    # process 0 refuses the run directory (a run without --resume): both stop, process 1 with process 0's reason
    before = {p: p.stat().st_mtime_ns for p in run.rglob("*")}
    p0, p1 = _start_pair(procs, tmp_path, "refused", [])
    assert p0.wait(timeout=120) == 1 and p1.wait(timeout=120) == 1, p0.tail() + p1.tail()
    assert "already holds a run" in p0.stderr(), p0.tail()
    assert "process 0 failed to prepare the run directory" in p1.stderr() and "already holds a run" in p1.stderr(), \
        p1.tail()
    assert before == {p: p.stat().st_mtime_ns for p in run.rglob("*")}  # nothing touched

    # processes started with different job options stop at once, all of them saying so
    p0, p1 = _start_pair(procs, tmp_path, "mismatch", ["--force"], extra1=["--rollouts", "3"])
    assert p0.wait(timeout=120) == 1 and p1.wait(timeout=120) == 1, p0.tail() + p1.tail()
    for p in (p0, p1):
        assert "process(es) 1 of the job were started with other job options" in p.stderr(), p.tail()
    assert before == {p: p.stat().st_mtime_ns for p in run.rglob("*")}

    # process 1 killed before the first collective (both compiling): process 0 stops all the same
    p0, p1 = _start_pair(procs, tmp_path, "early", ["--force"])
    _wait_for(lambda: "process 1 of 2" in p1.stdout(), "process 1 joining", 180, [p0, p1])
    code, stopped_after = _kill(p1, p0)
    err = p0.stderr()
    assert code != 0 and stopped_after < HEARTBEAT_S + 60, p0.tail()
    assert "stopped on the error above" in err or "stopped sending heartbeats" in err, p0.tail()
    how = "heartbeat check" if "stopped sending heartbeats" in err else "failed collective"
    print(f"process 0 stopped {stopped_after:.1f} s after process 1 was killed before the first collective ({how})")

    # a killed process 0 (the coordinator) stops process 1 too
    p0, p1 = _start_pair(procs, tmp_path, "coordinator", ["--force"])
    _wait_for(lambda: "process 1 of 2" in p1.stdout(), "process 1 joining", 180, [p0, p1])
    code, stopped_after = _kill(p0, p1)
    assert code != 0 and stopped_after < HEARTBEAT_S + 60, p1.tail()
    print(f"process 1 stopped {stopped_after:.1f} s after process 0 was killed")


@pytest.mark.parametrize("args,message", [
    (["--num-processes", "2"], "--num-processes given without --coordinator and --process-id"),
    (["--coordinator", "127.0.0.1", "--num-processes", "2", "--process-id", "0"], "needs a port"),
    (["--coordinator", "127.0.0.1:x", "--num-processes", "2", "--process-id", "0"], "port must be an integer"),
    (["--coordinator", ":8476", "--num-processes", "2", "--process-id", "0"], "needs a host"),
    (["--coordinator", "127.0.0.1:8476", "--num-processes", "2", "--process-id", "2"], "must be one of 0 .. 1"),
    (["--coordinator", "127.0.0.1:8476", "--num-processes", "0", "--process-id", "0"], "--num-processes must be >= 1"),
    (["--heartbeat-timeout", "0"], "--heartbeat-timeout must be >= 1"),
])
def test_bad_process_options_are_clear_errors(args, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli.train_main(["--task", "linear", "--out", str(tmp_path / "x"), *args])
    assert e.value.code == 1
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


# --------------------------------------------------------------------------- the helpers, in this one process


class _FakeDevice:
    platform = "cpu"

    def __init__(self, i: int, process: int):
        self.id, self.process_index = i, process

    def __repr__(self):
        return f"dev{self.id}@p{self.process_index}"


def test_meshes_take_the_same_number_of_devices_from_every_process(monkeypatch):
    import jax

    from vicjax import sharding as vs

    devs = [_FakeDevice(0, 0), _FakeDevice(1, 0), _FakeDevice(2, 1), _FakeDevice(3, 1)]
    monkeypatch.setattr(jax, "devices", lambda: devs)
    monkeypatch.setattr(jax, "process_count", lambda: 2)
    assert vs.select_devices(2) == [devs[0], devs[2]]
    assert vs.select_devices(4) == devs
    with pytest.raises(ValueError, match="multiple of 2 devices"):
        vs.select_devices(3)
    with pytest.raises(ValueError, match="cannot be shared by the 2 processes"):
        vs.mesh_for_batch(None, 3)
    with pytest.raises(ValueError, match="multiple of 2 devices"):
        vs.mesh_for_batch(1, 4)  # one device would leave process 1 out


def test_helpers_with_one_process():
    import jax
    import jax.numpy as jnp

    from vicjax import sharding as vs

    tree = {"a": jnp.arange(3.0), "key": jax.random.key(0)}
    assert vs.fully_addressable(tree) is tree and vs.broadcast_from_primary(tree) is tree
    assert vs.put(tree, vs.replicated(vs.make_mesh(1)))["a"].tolist() == [0.0, 1.0, 2.0]
    assert vs.is_primary() and vs.primary_first(lambda: 5, "count") == 5
    with pytest.raises(KeyError):
        vs.primary_first(lambda: {}["x"], "look up")
    assert vs.failed_on_every_process(KeyError("x"))
    assert vs.parse_coordinator("10.0.0.1:8476") == ("10.0.0.1", 8476)
    assert vs.parse_coordinator("[::1]:8476") == ("[::1]", 8476)
    with pytest.raises(ValueError, match="from 1 to 65535"):
        vs.parse_coordinator("host:70000")
