"""Reproduce the paper's Table I and Table II in simulation (``vicjax.experiments``).

Full setting (the lead's GPU run; resumable: cells already in ``OUT/results.json`` with the
same settings are kept, so the same command continues a run cut off by a time limit)::

    python benchmarks/experiments.py --out $OUT/experiments

Reduced CPU/CI setting (task peg, kinematics only vs ours, 2 seeds, 8 trials, 3 iterations)::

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
import sys
import time
from pathlib import Path

import vicjax  # noqa: F401  (XLA flags before jax starts)


def _tuple(s: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in s.split(",") if x.strip())


def _floats(s: str) -> tuple[float, ...]:
    return tuple(float(x) for x in _tuple(s))


def parse(argv=None) -> argparse.Namespace:
    from vicjax import experiments as E

    p = argparse.ArgumentParser(prog="experiments.py", description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, default=None, help="output folder (results.json, results.md)")
    p.add_argument("--reduced", action="store_true",
                   help="the CI setting: task peg, kinematic vs opspace, 2 seeds, 8 trials, 3 iterations, no Table II")
    p.add_argument("--tasks", type=_tuple, default=None, help="comma-separated tasks (default: all four)")
    p.add_argument("--methods", type=_tuple, default=None, help="comma-separated Table I methods (default: all five)")
    p.add_argument("--table1-policy", default=None, help="controller of the Table I rows: lg (iLQG, the paper's) or nn")
    p.add_argument("--seeds", type=int, default=None, help="seeds per cell (vmapped)")
    p.add_argument("--trials", type=int, default=None, help="mean-action evaluation trials per seed and setting")
    p.add_argument("--iterations", type=int, default=None, help="most iterations per seed (stops at convergence)")
    p.add_argument("--rollouts", type=int, default=None, help="samples per iteration (paper: 4)")
    p.add_argument("--offsets", type=_floats, default=None, help="Table II base offsets in metres")
    p.add_argument("--tell-controller", dest="table2_tell_controller", action=argparse.BooleanOptionalAction,
                   default=None, help="Table II / beyond: re-solve IK for the moved plate (the controller is told; "
                                      "default: only the plate moves)")
    p.add_argument("--no-table1", action="store_true", help="skip Table I")
    p.add_argument("--table2", action=argparse.BooleanOptionalAction, default=None, help="run Table II")
    p.add_argument("--beyond", action=argparse.BooleanOptionalAction, default=None,
                   help="run the multi-condition training (beyond the paper)")
    p.add_argument("--beyond-conditions", type=int, default=None, help="training conditions of the beyond run")
    p.add_argument("--seed", type=int, default=None, help="first training seed")
    p.add_argument("--devices", type=int, default=None, help="shard the seed axis over this many devices")
    p.add_argument("--fresh", action="store_true", help="ignore an existing OUT/results.json (default: resume)")
    p.add_argument("--results-md", type=Path, default=None, help="(re)generate this RESULTS.md and exit")
    p.add_argument("--from", dest="sources", nargs="*", default=[], metavar="TITLE=RESULTS.json",
                   help="sections of --results-md")
    p.add_argument("--discussion", type=Path, default=Path(__file__).with_name("results_discussion.md"),
                   help="discussion text of --results-md")
    return p.parse_args(argv)


def settings_from(args) -> "object":
    import dataclasses

    from vicjax import experiments as E

    base = E.REDUCED if args.reduced else E.FULL
    kw = {}
    for name in ("tasks", "methods", "table1_policy", "seeds", "trials", "iterations", "rollouts", "offsets", "table2",
                 "table2_tell_controller", "beyond", "beyond_conditions", "seed", "devices"):
        v = getattr(args, name)
        if v is not None:
            kw[name] = v
    if args.no_table1:
        kw["tasks"], kw["methods"] = (), ()
    return dataclasses.replace(base, **kw)


def results_md(args) -> None:
    from vicjax import experiments as E

    sections = []
    for src in args.sources:
        title, _, path = src.rpartition("=")
        if not path:
            raise SystemExit(f"--from needs TITLE=PATH, got {src!r}")
        p = Path(path)
        sections.append((title, E.load_results(p) if p.exists() else None, "" if p.exists() else f"({p} not found)"))
    discussion = args.discussion.read_text() if args.discussion.exists() else "(no discussion file)"
    args.results_md.write_text(E.results_document(sections, discussion))
    print(f"wrote {args.results_md}")


def main(argv=None) -> dict | None:
    args = parse(argv)
    if args.results_md is not None:
        results_md(args)
        return None
    import json

    from vicjax import experiments as E

    vicjax.enable_compilation_cache()  # MJX train steps take minutes to compile on a CPU
    try:
        settings = settings_from(args)
    except ValueError as e:
        raise SystemExit(f"experiments.py: {e}")
    previous = None
    if args.out is not None and (args.out / "results.json").exists() and not args.fresh:
        previous = E.load_results(args.out / "results.json")
    t0 = time.perf_counter()

    def say(line: str) -> None:
        print(f"[{time.perf_counter() - t0:7.1f} s] {line}", flush=True)

    def save(res):
        if args.out is not None:
            E.write_results(res, args.out)

    results = E.run_experiments(settings, progress=say, previous=previous, on_cell=save)
    save(results)
    print(E.results_markdown(results))
    if args.out is not None:
        print(f"results in {args.out / 'results.json'} and {args.out / 'results.md'}")
    return results


if __name__ == "__main__":
    main(sys.argv[1:])
