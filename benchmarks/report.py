"""Print the benchmark tables of benchmarks/README.md from the JSON files the benchmarks wrote.

    python benchmarks/report.py                      # every file in benchmarks/results/ it knows
    python benchmarks/report.py results/dynamics_cpu.json ...   # only these files
    python benchmarks/report.py --update benchmarks/README.md   # rewrite the README's tables in place

Each file is recognised by its name's prefix (the benchmark that wrote it): ``ilqg_``
(``bench_ilqg.py``), ``cpu_limits_`` (``bench_cpu_limits.py``), ``dynamics_`` (``bench_dynamics.py``),
``rollout_`` (``bench_rollout.py``), ``tasks_`` (``bench_tasks.py``), ``mjx_profile_``
(``bench_mjx_profile.py``), ``train_step_`` (``bench_train_step.py``), ``while_latency_``
(``probe_while_latency.py``), ``gpu_determinism_`` (``probe_gpu_determinism.py``). Each table
is printed as Markdown under a heading that names the file and the machine in it. With
``--update DOC``, every block of DOC between ``<!-- report FILE -->`` and ``<!-- end report -->`` is
replaced by FILE's table (FILE relative to benchmarks/results/). Needs only the standard library.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def _ms(s):
    return "-" if s is None else f"{1e3 * s:.2f}"


def _table(header: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def ilqg(d: dict) -> str:
    """Backward pass, one problem (ms; the JAX methods in float32), each against the NumPy reference loop
    of its dU; the fastest method per batch size; the C-step's eta searches."""
    ref = {r["dU"]: r["time_s"] for r in d["single"] if r["impl"].startswith("NumPy reference")}
    rows = [[r["dU"], r["impl"], r["dtype"], _ms(r["time_s"]), f"{ref[r['dU']] / r['time_s']:.1f}x"]
            for r in d["single"] if r["dU"] in ref and (r["dtype"] == "float32" or r["impl"].startswith("NumPy"))]
    parts = ["backward pass, T = %d, dX = %d, one problem:" % (d["T"], d["dX"]), "",
             _table(["dU", "implementation", "dtype", "ms", "vs NumPy reference"], rows)]
    rows = [r for r in d.get("batch", []) if "time_s" in r]
    if rows and "gflops" in rows[0]:  # every implementation, with the arithmetic rate it reached
        peak = any(r.get("fp32_peak_fraction") is not None for r in rows)
        parts += ["", "batched (vmap), time per batch; GFLOP/s counted as `Fm' (Vxx Fm)` per step"
                  + (" (% of the card's float32 peak without tensor cores):" if peak else ":"), "",
                  _table(["dU", "B", "implementation", "ms", "GFLOP/s"] + (["% of peak"] if peak else []),
                         [[r["dU"], r["B"], r["impl"], _ms(r["time_s"]), f"{r['gflops']:.0f}"]
                          + ([f"{100 * r['fp32_peak_fraction']:.1f}"] if peak else []) for r in rows])]
    elif rows:
        best = {}
        for r in rows:  # the fastest implementation per (dU, B)
            if (r["dU"], r["B"]) not in best or r["time_s"] < best[r["dU"], r["B"]]["time_s"]:
                best[r["dU"], r["B"]] = r
        parts += ["", "batched (vmap), the fastest implementation per batch size, time per batch:", "",
                  _table(["dU", "B", "implementation", "ms"], [[r["dU"], r["B"], r["impl"], _ms(r["time_s"])]
                                                               for r in best.values()])]
    if d.get("cstep"):
        parts += ["", "C-step (eta search to the KL step):", "",
                  _table(["search", "start", "passes", "rounds", "ms"],
                         [[r["search"], r["start"], r["passes"], r["rounds"], _ms(r["time_s"])] for r in d["cstep"]])]
    return "\n".join(parts)


def cpu_limits(d: dict) -> str:
    """What the CPU delivers against what a 20x speed-up over the references would need."""
    pk = d["peak"]
    parts = [f"float32 GEMM 2048^3: NumPy 1 thread {pk['numpy_gemm_2048_1thread_gflops_wall']:.0f} GFlop/s, XLA "
             f"{pk['xla_gemm_2048_gflops_wall']:.0f} GFlop/s on {pk['xla_gemm_2048_threads']:.1f} threads", "",
             _table(["dU", "NumPy reference (f64), ms", "20x budget, ms", "backward_pass (auto, f32), ms", "speed-up",
                     "the two products alone (XLA), ms", "the same in C, ms"],
                    [[r["dU"], f"{r['numpy_reference_f64_min_ms']:.1f}", f"{r['budget_20x_reference_ms']:.2f}",
                      f"{r['backward_pass_auto_f32_min_ms']:.2f}", f"{r['speedup_min']:.1f}x",
                      f"{r['jax_dots_floor_f32_min_ms']:.2f}",
                      "-" if r.get("c_dots_floor_f32_min_ms") is None else f"{r['c_dots_floor_f32_min_ms']:.2f}"]
                     for r in d["ilqg"]]), "",
             _table(["N", "points", "reference EM iteration, ms", "vicjax EM iteration, ms", "speed-up",
                     "GFlop/s a 20x refit needs"],
                    [[r["N"], r["points"], f"{r['ref_em_iter_ms']:.0f}", f"{r['jax_em_iter_ms']:.1f}",
                      f"{r['em_speedup']:.1f}x", f"{r['gflops_for_20x_em']:.0f}"] for r in d["dynamics"]]),
             "", "(minima over the rounds)"]
    return "\n".join(parts)


def dynamics(d: dict) -> str:
    """fit_dynamics and a GMM refit against the NumPy reference."""
    return _table(["N", "points", "fit (ms)", "reference fit (ms)", "speed-up", "refit (ms)", "reference refit (ms)",
                   "speed-up"],
                  [[r["N"], r["points"], _ms(r["fit_jax_s"]), _ms(r["fit_ref_s"]), f"{r['fit_speedup']:.0f}x",
                    _ms(r["refit_jax_s"]), _ms(r["refit_ref_s"]), f"{r['refit_speedup']:.1f}x"] for r in d["rows"]])


def rollout(d: dict) -> str:
    """MJX rollouts against native MuJoCo on the host's threads (physics steps per second)."""
    return _table(["kind", "batch", "start", "physics steps/s", "compile (s)"],
                  [[r["kind"] + (f" ({r['threads']} threads)" if "threads" in r else ""), r["batch"],
                    r.get("state", "-"), f"{r['steps_per_s']:,.0f}",
                    "-" if r.get("compile_s") is None else f"{r['compile_s']:.0f}"] for r in d["rows"]])


def tasks(d: dict) -> str:
    return d["table"]


def mjx_profile(d: dict) -> str:
    return d["table"] + ("\n\n" + d["stage_table"] if d.get("stage_table") else "")


def train_step(d: dict) -> str:
    """One MDGPS train step (s) after its compile (and its physics backend, where recorded)."""
    impl = any(r.get("impl") for r in d["results"]) or d.get("platform") == "gpu"
    return _table(["env"] + (["physics"] if impl else []) + ["samples", "conditions", "step (s)", "of it rollouts (s)",
                                                            "compile (s)"],
                  [[r["env"]] + ([r.get("impl") or "jax"] if impl else []) +
                   [r["num_samples"], r["conditions"], f"{r['step_s']:.2f}",
                    "-" if r.get("rollout_s") is None else f"{r['rollout_s']:.2f}", f"{r['compile_s']:.0f}"]
                   for r in d["results"]])


def while_latency(lines: list[dict]) -> str:
    """Per-step cost (us) of a data-dependent while loop of N trips, per XLA_FLAGS."""
    inner = sorted({r["inner"] for ln in lines for r in ln["rows"]})
    return _table(["XLA_FLAGS"] + [f"{n} trips (us/step)" for n in inner],
                  [[ln["xla_flags"] or "(none)"] + [next((f"{r['us_per_step']:.0f}" for r in ln["rows"] if r["inner"] == n), "-")
                                                     for n in inner] for ln in lines])


def gpu_determinism(lines: list[dict]) -> str:
    """The train step called repeatedly on the same state: time and leaves that differ from the first call."""
    return _table(["XLA_FLAGS", "best call (s)", "state leaves differing", "metric leaves differing"],
                  [[ln["xla_flags"] or "(none)", f"{ln['best_call_s']:.2f}",
                    f"{ln['step_state']['differing']} of {ln['step_state']['leaves']}",
                    f"{ln['step_metrics']['differing']} of {ln['step_metrics']['leaves']}"] for ln in lines])


def mjx_backends(d: dict) -> str:
    """MJX's JAX and Warp backends stepping the same batch of in-contact states (``bench_mjx_backends.py``):
    per-step latency, throughput and compile time, and how far Warp's final state is from JAX's."""
    if "rollouts" in d:
        return mjx_backend_rollouts(d)
    jax_cells = {(c["task"], c["batch"]): c for c in d["cells"] if c["impl"] == "jax"}
    rows = []
    for c in d["cells"]:
        if c["impl"] != "warp":
            continue
        j = jax_cells.get((c["task"], c["batch"]))
        vs = c.get("vs_jax") or {}
        rows.append([c["task"], c["batch"], c.get("graph_mode") or "-",
                     "-" if j is None else f"{j['step_ms']:.3f}", "-" if j is None else f"{j['steps_per_s']:,.0f}",
                     f"{c['step_ms']:.3f}", f"{c['steps_per_s']:,.0f}",
                     "-" if j is None else f"{j['step_ms'] / c['step_ms']:.1f}x",
                     "-" if j is None else f"{j['compile_s']:.0f} / {c['compile_s']:.0f}",
                     f"{vs['arm_qpos_maxabs']:.1e}" if "arm_qpos_maxabs" in vs else "-",
                     "yes" if c.get("bitwise_repeat") else "no",
                     "overflow" if c.get("warp_overflow") else "ok"])
    return _table(["task", "batch", "Warp graph mode", "JAX ms/step", "JAX steps/s", "Warp ms/step", "Warp steps/s",
                   "Warp speed-up", "compile JAX / Warp (s)", "arm qpos vs JAX (rad)", "Warp bit-reproducible",
                   "Warp buffers"], rows)


def mjx_backend_rollouts(d: dict) -> str:
    """vicjax's rollouts under both physics backends (``bench_mjx_backends.py --rollouts``): the time of
    one rollout of B trials after its compile, and whether Warp's trials end as the JAX backend's."""
    jax_cells = {(c["task"], c["batch"]): c for c in d["rollouts"] if c["impl"] == "jax"}
    rows = []
    for c in d["rollouts"]:
        j = jax_cells.get((c["task"], c["batch"]))
        if c["impl"] != "warp" or j is None:
            continue
        vs = c["vs_jax"]
        rows.append([c["task"], c["batch"], c["T"] * c["n_substeps"], f"{j['rollout_s']:.2f}", f"{c['rollout_s']:.2f}",
                     f"{j['rollout_s'] / c['rollout_s']:.1f}x", f"{j['compile_s']:.0f} / {c['compile_s']:.0f}",
                     f"{sum(j['success'])} / {sum(c['success'])} of {c['trials']}",
                     f"{vs['success_agree']} of {vs['of']}", f"{vs['final_depth_mm_maxabs']:.2f}",
                     "yes" if c.get("bitwise_repeat") else "no"])
    return _table(["task", "trials", "physics steps", "JAX rollout (s)", "Warp rollout (s)", "Warp speed-up",
                   "compile JAX / Warp (s)", "inserted JAX / Warp", "same outcome", "final depth vs JAX (mm)",
                   "Warp bit-reproducible"], rows)


def native_rollout(d: dict) -> str:
    """vicjax's rollouts against the same rollouts in native MuJoCo + NumPy (``bench_native_rollout.py``)."""
    return _table(["task", "trials x control x physics steps", "vicjax, MJX (s)", "vicjax, impl='native' (s)",
                   "native MuJoCo + NumPy (s)",
                   "mj_step alone (s)", "vicjax MJX time / NumPy time", "vicjax MJX compile (s)", "state difference before contact",
                   "final depth vicjax / native (mm)"],
                  [[r["task"], f"{r['trials']} x {r['T']} x {r['n_substeps']}", f"{r['vicjax_s']:.3f}",
                    "-" if r.get("vicjax_native_s") is None else f"{r['vicjax_native_s']:.3f}", f"{r['native_s']:.3f}",
                    f"{r['native_physics_s']:.3f}", f"{r['vicjax_s'] / r['native_s']:.1f}x", f"{r['compile_s']:.0f}",
                    f"{r['x_maxabs_before_contact']:.1e}",
                    f"{r['vicjax_final_depth_mm']:.1f} / {r['native_final_depth_mm']:.1f}"] for r in d["results"]])


def capture_window(d: dict) -> str:
    """Success against each trial's start error (``capture_window.py``): the aim's lateral error, the
    work piece's start angle, where the misses stopped."""
    pct = lambda r: f"{100 * r['rate']:.0f} [{100 * r['ci95'][0]:.0f}, {100 * r['ci95'][1]:.0f}]"  # noqa: E731
    s = d["success"]
    rows = [["all trials", "", f"{s['successes']} / {s['trials']}", pct(s)]]
    rows += [["aim off the goal axis (mm)", f"{r['lo']:.2f}-{r['hi']:.2f}" if r["hi"] != float("inf") else f"> {r['lo']:.2f}",
              f"{r['successes']} / {r['trials']}", pct(r)] for r in d["by_aim_lateral_mm"]]
    rows += [["work piece off the assembled angle (deg)", f"{r['lo']:+.0f} to {r['hi']:+.0f}",
              f"{r['successes']} / {r['trials']}", pct(r)] for r in d.get("by_work_angle_deg", [])]
    st, q = d["stopped"], d.get("partway_depth_mm_quantiles")
    rows.append(["misses stopped", f"on the top face {st['top']}, partway {st['partway']}"
                 + (f" (median depth {q[1]:.1f} mm)" if q else ""), "", ""])
    if d.get("seated_window_deg"):
        lo, hi = d["seated_window_deg"]
        rows.append(["seated parts clear each other", f"work piece {lo:+.2f} to {hi:+.2f} deg", "", ""])
    return f"{d['policy']}; protocol {d['protocol']}, {d['trials']} trials (eval seed {d['seed']})\n\n" + _table(
        ["start error", "range", "seated / trials", "% [95% CI]"], rows)


def _machine_name(m: dict) -> str:
    return m.get("device_kind") or m.get("device") or (m.get("gpu") or "?").split(",")[0]


KINDS = {"ilqg_": ilqg, "cpu_limits_": cpu_limits, "dynamics_": dynamics, "rollout_": rollout, "tasks_": tasks,
         "mjx_profile_": mjx_profile, "train_step_": train_step, "while_latency_": while_latency,
         "gpu_determinism_": gpu_determinism, "mjx_backends_": mjx_backends, "native_rollout_": native_rollout,
         "capture_window_": capture_window}


def machine(d) -> str:
    """The machine a file names (its device, and host details where recorded)."""
    if isinstance(d, list):
        d = d[0]
    m = d.get("meta", d)
    if isinstance(m.get("machine"), dict):  # bench_mjx_backends.py: {"gpu", "versions", ...}
        m = {**m["machine"], **m["machine"].get("versions", {})}
    dev = _machine_name(m)
    extra = ", ".join(f"{k} {m[k]}" for k in ("jax", "mujoco", "mujoco-warp") if m.get(k))
    return f"{dev}" + (f" ({extra})" if extra else "")


def report(path: Path) -> str:
    """The Markdown section of one results file; ``ValueError`` if its kind is unknown."""
    kind = next((k for k in KINDS if path.name.startswith(k)), None)
    if kind is None:
        raise ValueError(f"{path.name}: not a benchmark results file (known prefixes: {', '.join(KINDS)})")
    text = path.read_text()
    data = [json.loads(ln) for ln in text.splitlines() if ln.strip()] if path.suffix == ".jsonl" else json.loads(text)
    return f"#### `{path.name}`: {machine(data)}\n\n{KINDS[kind](data)}\n"


def report_many(paths: list[Path]) -> str:
    """One table for several results files of one kind whose tables have the same columns, a row per
    file's row with the file and its machine in front; ``ValueError`` otherwise."""
    if len(paths) == 1:
        return report(paths[0])
    head, rows = None, []
    for path in paths:
        _, body = report(path).split("\n\n", 1)
        lines = body.strip().splitlines()
        if len(lines) < 3 or any(not ln.startswith("|") for ln in lines) or (head is not None and lines[:2] != head):
            raise ValueError(f"{path.name}: its table does not have the columns of {paths[0].name}'s; report it alone")
        head = lines[:2]
        data = [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()] if path.suffix == ".jsonl" \
            else json.loads(path.read_text())
        rows += [f"| `{path.name}` | {machine(data)} {ln}" for ln in lines[2:]]
    return "\n".join([f"| file | machine {head[0]}", f"|---|---{head[1]}", *rows]) + "\n"


BLOCK = re.compile(r"(<!-- report ([^>]+?) -->\n).*?(<!-- end report -->)", re.S)


def update(doc: Path) -> int:
    """Rewrite the report blocks of ``doc`` in place (a block names one results file, or several of one
    kind for one table); returns how many there were."""
    text = doc.read_text()
    n = len(BLOCK.findall(text))
    doc.write_text(BLOCK.sub(lambda m: m.group(1) + report_many([RESULTS / f for f in m.group(2).split()]) + "\n"
                             + m.group(3), text))
    return n


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("files", nargs="*", type=Path,
                   help="results files (default: every benchmark file in benchmarks/results/)")
    p.add_argument("--update", type=Path, metavar="DOC", help="rewrite DOC's report blocks in place instead")
    args = p.parse_args(argv)
    if args.update is not None:
        try:
            n = update(args.update)
        except (OSError, ValueError) as e:
            print(f"report.py --update: {e}", file=sys.stderr)
            return 2
        print(f"report.py: {n} table(s) rewritten in {args.update}")
        return 0
    files = args.files or sorted(f for f in RESULTS.iterdir() if any(f.name.startswith(k) for k in KINDS))
    for f in files:
        if not f.exists():
            print(f"report.py: {f} does not exist", file=sys.stderr)
            return 2
        try:
            print(report(f))
        except ValueError as e:
            print(f"report.py: {e}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
