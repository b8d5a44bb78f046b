"""Do two `experiments.py` runs of the same command agree? (a reproducibility check)

    python benchmarks/compare_runs.py A/results.json B/results.json

For every cell in both files (matched by group and policy) and every seed: the first training
iteration (counted from 1) whose mean sample cost differs between the runs (compared exactly: the files hold the
float32 costs at full precision), and whether the evaluation's success counts agree at every offset.
Exits 0 when every cell agrees to the bit in training and evaluation, 1 when some differ, 2 on bad
input (a file that is not a results.json, or two runs with no cell in common).
"""
from __future__ import annotations

import argparse
import json
import sys


def _cells(path: str) -> dict:
    try:
        with open(path) as f:
            data = json.load(f)
        return {(c["group"], c["policy"]): c for c in data["cells"]}
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"compare_runs: {path} is not an experiments.py results.json ({type(e).__name__}: {e})", file=sys.stderr)
        sys.exit(2)


def compare(a: dict, b: dict) -> list[str]:
    """One line per differing seed or evaluation offset of two cells; empty if they agree."""
    out = []
    for s, (ha, hb) in enumerate(zip(a["history"], b["history"])):
        first = next((i for i, (x, y) in enumerate(zip(ha, hb)) if x["cost"] != y["cost"]), None)
        if first is None and len(ha) != len(hb):
            first = min(len(ha), len(hb))
        if first is not None:
            x = ha[first]["cost"] if first < len(ha) else None
            y = hb[first]["cost"] if first < len(hb) else None
            out.append(f"seed {s}: training parts at iteration {first + 1} of {max(len(ha), len(hb))} "
                       f"(mean sample cost {x} vs {y})")
    for off in sorted(set(a.get("eval", {})) | set(b.get("eval", {})), key=float):
        ca = [p["successes"] for p in a.get("eval", {}).get(off, {}).get("per_seed", [])]
        cb = [p["successes"] for p in b.get("eval", {}).get(off, {}).get("per_seed", [])]
        if ca != cb:
            out.append(f"evaluation at {float(off) * 100:g} cm: successes per seed {ca} vs {cb}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a")
    ap.add_argument("b")
    args = ap.parse_args(argv)
    ca, cb = _cells(args.a), _cells(args.b)
    common = [k for k in ca if k in cb]
    if not common:
        print("compare_runs: the two runs have no cell in common", file=sys.stderr)
        return 2
    differ = False
    for k in common:
        lines = compare(ca[k], cb[k])
        differ |= bool(lines)
        print(f"{k[0]} ({k[1]}): " + ("bit-identical training costs and evaluation counts" if not lines else ""))
        for line in lines:
            print("  " + line)
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
