"""Reproduce the paper's Table I and Table II in simulation (``vicjax.experiments``).

Full setting (the paper's protocol, best on a GPU; resumable: cells already in ``OUT/results.json`` with the
same settings are kept, so the same command continues a run cut off by a time limit)::

    python benchmarks/experiments.py --full --out $OUT/experiments

On a many-core GPU host, run the cells in parallel processes (compiles overlap on the
host's cores; the latency-bound rollouts of several processes interleave on the one GPU;
``OUT/cells/KEY/`` holds each worker's log and results, merged into ``OUT/results.json``)::

    python benchmarks/experiments.py --out $OUT/experiments --workers 10

One cell only (keys ``table:task:method:policy:conditions``)::

    python benchmarks/experiments.py --out runs/one --cells table1:gear:opspace:lg:1

Every option of ``vicjax-train`` but the cell axes (``--task``, ``--method``, ``--policy``,
``--conditions``) is a flag here too, for every cell (``vicjax.experiments.Settings``)::

    python benchmarks/experiments.py --out runs/t1-aw4 --action-weight 1e-4 --search twist --seeds 2

Reduced CPU/CI-sized setting (task peg, kinematics only vs ours with the published peg cell's
settings: 2 seeds x 16 trials, 2 iterations, action weight 1e-4, --search twist; ~5 min on a 2-core CPU)::

    python benchmarks/experiments.py --reduced --out runs/experiments-reduced

Regenerate ``benchmarks/RESULTS.md`` from results files::

    python benchmarks/experiments.py --results-md benchmarks/RESULTS.md \\
        --from "reduced CPU setting=runs/experiments-reduced/results.json" "full GPU setting=gpu/results.json"

Writes ``OUT/results.json`` (every cell: per-seed training histories, iterations to first
success / convergence, per-seed and pooled evaluation counts with Wilson 95% intervals,
wall times, the machine) after every cell, and ``OUT/results.md`` (the tables).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
import typing
from pathlib import Path

import vicjax  # first: sets the XLA flags before JAX starts
from vicjax import config as C
from vicjax import experiments as E


def _tuple(s: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in s.split(",") if x.strip())


def _floats(s: str) -> tuple[float, ...]:
    return tuple(float(x) for x in _tuple(s))


def _add_job_options(p: argparse.ArgumentParser) -> None:
    """One flag per job option of ``vicjax.experiments.Settings`` (the ``vicjax.config.JobConfig``
    options but the cell axes), named and typed as in the tree, with its help text from there.
    Every flag defaults to the base setting's value (``--reduced`` or the full protocol); an
    optional choice also takes ``off`` (no value: e.g. ``--search off``)."""
    hints = {}
    for cls in C.SECTIONS.values():
        hints.update(typing.get_type_hints(cls))
    group = p.add_argument_group("job options (every cell; vicjax-train's options of the same name)")
    for name in E.job_options(E.FULL):
        t, kw = hints[name], {}
        args = typing.get_args(t)
        optional = typing.get_origin(t) is typing.Union and type(None) in args
        if optional:
            t = next(a for a in args if a is not type(None))
        if typing.get_origin(t) is typing.Literal:
            kw["choices"] = typing.get_args(t) + (("off",) if optional else ())
        elif t is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(t) is tuple:
            kw.update(type=float, nargs="+", metavar="X")
        else:
            kw["type"] = t
        group.add_argument(C.flag(name), dest=name, default=None, help=C.option_help(name), **kw)


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="experiments.py", description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=None, help="output folder (results.json, results.md)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--full", action="store_true",
                      help="the full protocol (the default): every Table I cell, Table II and beyond the paper, 3 seeds x "
                           "100 trials")
    size.add_argument("--reduced", action="store_true",
                      help="the CI-sized setting: task peg, kinematic vs opspace, 2 seeds x 16 trials, 2 iterations, "
                           "action weight 1e-4, --search twist, no Table II")
    p.add_argument("--tasks", type=_tuple, default=None, help="comma-separated tasks (default: all four)")
    p.add_argument("--methods", type=_tuple, default=None, help="comma-separated Table I methods (default: all five)")
    p.add_argument("--table1-policy", default=None, help="controller of the Table I rows: lg (iLQG, the paper's) or nn")
    p.add_argument("--trials", type=int, default=None, help="mean-action evaluation trials per seed and setting")
    p.add_argument("--offsets", type=_floats, default=None, help="Table II base offsets in metres")
    p.add_argument("--tell-controller", dest="table2_tell_controller", action=argparse.BooleanOptionalAction,
                   default=None, help="Table II / beyond: re-solve IK for the moved plate (the controller is told; "
                                      "default: only the plate moves)")
    p.add_argument("--no-table1", action="store_true", help="skip Table I")
    p.add_argument("--table2", action=argparse.BooleanOptionalAction, default=None, help="run Table II")
    p.add_argument("--beyond", action=argparse.BooleanOptionalAction, default=None,
                   help="run the multi-condition training (beyond the paper)")
    p.add_argument("--beyond-conditions", type=int, default=None, help="training conditions of the beyond run")
    p.add_argument("--select", choices=("last", "best"), default=None,
                   help="which controllers of each seed are evaluated: last (after the last iteration or convergence; "
                        "the paper's) or best (those rolled out at the iteration with the highest sample success, then "
                        "the lowest sample cost) (default: last)")
    p.add_argument("--fresh", action="store_true", help="ignore an existing OUT/results.json (default: resume)")
    p.add_argument("--cells", type=_tuple, default=None,
                   help="run only these cells, comma-separated keys table:task:method:policy:conditions "
                        "(e.g. table1:peg:opspace:lg:1; default: every planned cell)")
    p.add_argument("--workers", type=int, default=1,
                   help="cells run at once, one process each (needs --out; on a GPU the processes share it: "
                        "compiles overlap on the host's cores and the latency-bound rollouts interleave)")
    p.add_argument("--settings-json", type=Path, default=None, help=argparse.SUPPRESS)  # a worker's settings
    p.add_argument("--results-md", type=Path, default=None, help="(re)generate this RESULTS.md and exit")
    p.add_argument("--from", dest="sources", nargs="*", default=[], metavar="TITLE=RESULTS.json",
                   help="sections of --results-md in document order (the first that measures a cell gives the summary's figure); a TITLE starting with '+' repeats the previous "
                        "section's protocol with other seeds (pooled with it in the summary), one starting with '-' "
                        "is a variant or ablation (left out of the summary)")
    _add_job_options(p)
    return p.parse_args(argv)


def settings_from(args) -> "object":

    if args.settings_json is not None:
        return E.settings_from_dict(json.loads(args.settings_json.read_text()))
    base = E.REDUCED if args.reduced else E.FULL
    kw = {}
    for name in ("tasks", "methods", "table1_policy", "trials", "offsets", "table2", "table2_tell_controller", "beyond",
                 "beyond_conditions", "select", *E.job_options(base)):
        v = getattr(args, name)
        if v is not None:
            kw[name] = None if v == "off" else v
    if args.no_table1:
        kw["tasks"], kw["methods"] = (), ()
    return dataclasses.replace(base, **kw)


def results_md(args) -> None:
    sections = []
    for src in args.sources:
        title, _, path = src.rpartition("=")
        if not path:
            raise SystemExit(f"--from needs TITLE=PATH, got {src!r}")
        # '+': the previous section's protocol with other seeds (pooled in the summary); '-': a variant
        role = {"+": "pool", "-": "variant"}.get(title[:1])
        p = Path(path)
        sections.append((title[1:] if role else title, E.load_results(p) if p.exists() else None,
                         "" if p.exists() else f"({p} not found)", role))
    try:
        doc = E.results_document(sections)
    except ValueError as e:
        raise SystemExit(f"experiments.py --results-md: {e}")
    args.results_md.write_text(doc)
    print(f"wrote {args.results_md}")


def main(argv=None) -> dict | None:
    args = parse(argv)
    if args.results_md is not None:
        results_md(args)
        return None

    vicjax.enable_compilation_cache()  # MJX train steps take minutes to compile on a CPU
    try:
        settings = settings_from(args)
    except ValueError as e:
        raise SystemExit(f"experiments.py: {e}")
    previous = None
    if args.out is not None and (args.out / "results.json").exists() and not args.fresh:
        try:
            previous = E.load_results(args.out / "results.json")
        except ValueError as e:  # also json.JSONDecodeError (a truncated or corrupt file)
            raise SystemExit(f"experiments.py: cannot resume from {args.out / 'results.json'}: {e}. Move it away "
                             "(or pass --fresh to start over; --fresh ignores every finished cell in it)")
    t0 = time.perf_counter()

    def say(line: str) -> None:
        print(f"[{time.perf_counter() - t0:7.1f} s] {line}", flush=True)

    def save(res):
        if args.out is not None:
            E.write_results(res, args.out)

    try:
        cells = E.select_cells(settings, args.cells)
    except ValueError as e:  # an unknown --cells key
        raise SystemExit(f"experiments.py: {e}")
    if args.workers > 1:
        if args.out is None:
            raise SystemExit("experiments.py: --workers needs --out (the workers' results are merged there)")
        results, failed = run_parallel(settings, cells, args, previous, say)
    else:
        results = E.run_experiments(settings, progress=say, previous=previous, on_cell=save, only=args.cells)
        failed = []
    save(results)
    print(E.results_markdown(results))
    if args.out is not None:
        print(f"results in {args.out / 'results.json'} and {args.out / 'results.md'}")
    if failed:
        raise SystemExit(f"experiments.py: {len(failed)} cell(s) failed: {', '.join(failed)} (logs in "
                         f"{args.out / 'cells'}); the others are in {args.out / 'results.json'}")
    return results


def _cell_dir(out: Path, key: str) -> Path:
    return out / "cells" / key.replace(":", "_")


def run_parallel(settings, cells, args, previous, say) -> tuple[dict, list[str]]:
    """Run ``cells`` (``select_cells`` tuples) in up to ``args.workers`` processes at once.

    Returns ``(merged results, keys of the cells whose worker failed)``.

    Each worker is this script with the same settings (``--settings-json``) and one cell
    (``--cells KEY --out OUT/cells/KEY``), so it resumes on its own too; its log is
    ``OUT/cells/KEY/log.txt``. After every finished worker the merged results are written
    to ``OUT/results.json`` (``vicjax.experiments.merge_results``). On a GPU the workers
    allocate device memory as they need it (``XLA_PYTHON_CLIENT_PREALLOCATE=false`` unless
    set), so several fit on one card.
    """

    settings_d = E.settings_to_dict(settings)
    done = {c.get("group", E.cell_id(c)) for c in (previous or {}).get("cells", [])} if (
        previous and E.same_settings(previous.get("settings"), settings)) else set()
    parts = [previous] if done else []
    queue = [E.cell_key(c) for c in cells if E.cell_key(c) not in done]
    for k in sorted(done):
        say(f"  {k}: done earlier, kept")
    args.out.mkdir(parents=True, exist_ok=True)
    sfile = args.out / "settings.json"
    sfile.write_text(json.dumps(settings_d, indent=1))
    env = dict(os.environ)
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    t0 = time.perf_counter()
    say(f"{len(queue)} cells in up to {args.workers} worker processes")
    running: dict[str, tuple] = {}
    failed: list[str] = []

    earlier_s = float(previous.get("total_s", 0.0)) if done else 0.0  # a resumed run's wall time adds up

    def merged() -> dict:
        return E.merge_results(settings, parts, total_s=earlier_s + time.perf_counter() - t0, workers=args.workers)

    try:
        while queue or running:
            while queue and len(running) < args.workers:
                key = queue.pop(0)
                d = _cell_dir(args.out, key)
                d.mkdir(parents=True, exist_ok=True)
                log = open(d / "log.txt", "a")
                cmd = [sys.executable, "-u", str(Path(__file__).resolve()), "--settings-json", str(sfile), "--cells", key,
                       "--out", str(d)] + (["--fresh"] if args.fresh else [])
                running[key] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), log,
                                time.perf_counter())
                say(f"  started {key}")
            time.sleep(1.0)
            for key, (proc, log, t_start) in list(running.items()):
                if proc.poll() is None:
                    continue
                log.close()
                del running[key]
                d = _cell_dir(args.out, key)
                lines = (d / "log.txt").read_text(errors="replace").splitlines()
                if proc.returncode == 0 and (d / "results.json").exists():
                    parts.append(E.load_results(d / "results.json"))
                    summary = [ln.split("->", 1)[1].strip() for ln in lines if "->" in ln]
                    say(f"  finished {key} in {time.perf_counter() - t_start:.0f} s" +
                        (f": {summary[-1]}" if summary else ""))
                    E.write_results(merged(), args.out)
                else:
                    failed.append(key)
                    tail = "\n      ".join(lines[-15:])
                    say(f"  FAILED {key} (exit {proc.returncode}); last lines of {d / 'log.txt'}:\n      {tail}")
    finally:  # interrupted (Ctrl-C, a time limit): stop the workers; finished cells are on disk
        for proc, log, _ in running.values():
            proc.terminate()
            proc.wait()
            log.close()
    return merged(), failed


if __name__ == "__main__":
    main(sys.argv[1:])
