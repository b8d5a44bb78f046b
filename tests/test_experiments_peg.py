"""The runner's reduced setting (``vicjax.experiments.REDUCED``) on task 1, ``peg`` (MJX), in CI.

The paper's Table I claim for task 1 at CI size: ours (iLQG with the operational-space force
controller, the settings of the published Table I ``peg`` cell: a residual on the task's
scripted press-and-search strategy, cost action weight 1e-4) against kinematics only, 2
seeds x 16 mean-action trials each, 2 training iterations of 4 rollouts. The runner's own
bookkeeping is checked on the real cells: cells, trial counts, per-seed and pooled counts,
the Wilson intervals (against their closed form), the iterations to first success and to
convergence (against the stored histories), the JSON round trip and the table.

Measured on the 2-core CI CPU from an empty compilation cache: ours 32/32 [89, 100] against
kinematics only 21/32 [48, 80]; alone 295-372 s (the kinematics-only
evaluation ~90 s, ours' training ~100 s and evaluation ~105 s, each mostly tracing and
compiling), in the test command 276-451 s (the most beside the other worker's compiles).
Without the search (3 iterations) ours gives about 30/32, an interval that touches kinematics
only's: not a clear margin at this size.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_experiments import _wilson  # the closed form, written out there

from vicjax import experiments as E


def test_reduced_peg_ours_beats_kinematics_only(tmp_path):
    st = E.REDUCED
    lines = []
    res = E.run_experiments(st, progress=lines.append, on_cell=lambda r: E.write_results(r, tmp_path))
    print("\n".join(lines))
    assert [c["group"] for c in res["cells"]] == ["table1:peg:kinematic:lg:1", "table1:peg:opspace:lg:1"]
    for c in res["cells"]:
        e = c["eval"]["0"]
        assert c["seeds"] == [0, 1] and c["trials_per_seed"] == st.trials
        assert [(p["seed"], p["trials"]) for p in e["per_seed"]] == [(0, st.trials), (1, st.trials)]
        k, n = sum(p["successes"] for p in e["per_seed"]), st.seeds * st.trials
        assert (e["successes"], e["trials"]) == (k, n) and e["success_rate"] == pytest.approx(k / n)
        assert e["seed_rates"] == pytest.approx([p["successes"] / st.trials for p in e["per_seed"]])
        assert e["ci95"] == pytest.approx(_wilson(k, n), abs=1e-12)
        assert len(c["history"]) == st.seeds and all(len(h) == i for h, i in zip(c["history"], c["iterations_run"]))
        for h, first, conv in zip(c["history"], c["first_success"], c["converged"]):
            assert (first, conv) == E.convergence([r["success"] for r in h], [r["cost"] for r in h],
                                                  st.rel_cost_tol, st.window)
    kin, ours = res["cells"]
    assert kin["iterations_run"] == [0, 0] and kin["first_success"] == [None, None]  # nothing learned
    assert all(1 <= i <= st.iterations for i in ours["iterations_run"])
    assert all(np.isfinite(r["cost"]) for h in ours["history"] for r in h)
    # the stored file is what the run returned, and its table shows both counts
    again = E.load_results(tmp_path / "results.json")
    assert [c["eval"] for c in again["cells"]] == [c["eval"] for c in res["cells"]]
    md = (tmp_path / "results.md").read_text()
    for c in (kin, ours):
        assert f"({c['eval']['0']['successes']}/{c['eval']['0']['trials']})" in md
    # a clear margin: the 95% intervals do not overlap
    ke, oe = kin["eval"]["0"], ours["eval"]["0"]
    print(f"ours {oe['successes']}/{oe['trials']} {oe['ci95']}, kinematics only {ke['successes']}/{ke['trials']} "
          f"{ke['ci95']}, {res['total_s']:.0f} s")
    assert oe["ci95"][0] > ke["ci95"][1], (oe, ke)
