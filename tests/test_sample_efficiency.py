"""``benchmarks/sample_efficiency.py``'s bookkeeping: steps and seconds to a success rate, the
pooled final / best success, and ``--from`` merging runs made in parts (no training here: the
script's runs are checked end to end by its ``--quick`` setting)."""

import json

import pytest

from _scripts import load_benchmark
from vicjax.stats import proportion_ci


@pytest.fixture(scope="module")
def script():
    return load_benchmark("sample_efficiency")


def _curve(points):
    return [dict(steps=s, seconds=t, successes=k, trials=n) for s, t, k, n in points]


def _results(curves, device="gpu: test card"):
    return {"machine": {"device": device}, "settings": {"seeds": len(next(iter(next(iter(curves.values())).values())))},
            "curves": curves}


def test_steps_and_seconds_to_each_target_and_the_pooled_success(script):
    a = _curve([(400, 70.0, 70, 100), (800, 71.0, 85, 100), (1200, 72.0, 91, 100), (1600, 73.0, 80, 100)])
    b = _curve([(400, 65.0, 81, 100), (800, 66.0, 84, 100), (1200, 67.0, 79, 100), (1600, 68.0, 88, 100)])
    assert script.first_reaching(a, 0.8)["steps"] == 800 and script.first_reaching(a, 0.9)["steps"] == 1200
    assert script.first_reaching(b, 0.9) is None
    table = script.summary_table(_results({"peg": {"mdgps": [a, b]}}), [0.8, 0.9]).splitlines()
    assert len(table) == 3 and table[0].count("|") == table[2].count("|") == 10
    cells = [c.strip() for c in table[2].strip("|").split("|")]
    assert cells[:3] == ["peg", "mdgps", "2"]
    assert cells[3] == "600 [400, 800] (2/2)" and cells[4] == "68 [65, 71]"  # median of 400 and 800 steps
    assert cells[5] == "1.2e+03 [1.2e+03, 1.2e+03] (1/2)" and cells[6] == "72 [72, 72]"
    lo, hi = proportion_ci(80 + 88, 200)  # the last evaluations, pooled
    assert cells[7] == f"84% [{100 * lo:.0f}, {100 * hi:.0f}]"
    lo, hi = proportion_ci(91 + 88, 200)  # each seed's best evaluation
    assert cells[8] == f"90% [{100 * lo:.0f}, {100 * hi:.0f}]"
    never = script.summary_table(_results({"gear": {"sac": [_curve([(1000, 5.0, 0, 100)])]}}), [0.8])
    assert "not reached (0/1) | not reached | 0% [0, 4]" in never


def test_from_merges_runs_made_in_parts(script, tmp_path, capsys):
    first = _results({"peg": {"ppo": [_curve([(1000, 5.0, 80, 100)])]}})
    second = {**_results({"peg": {"ppo": [_curve([(1000, 6.0, 90, 100)])]},
                          "gear": {"mdgps": [_curve([(400, 60.0, 82, 100)])]}}, device="gpu: other card"),
              "total_s": 12.0}
    files = []
    for i, r in enumerate((first, second)):
        files.append(tmp_path / f"part{i}.json")
        files[-1].write_text(json.dumps(r))
    out, png = tmp_path / "all.json", tmp_path / "all.png"
    assert script.main(["--from", *map(str, files), "--out", str(out), "--plot", str(png), "--target", "0.85"]) == 0
    merged = json.loads(out.read_text())
    assert [c[0]["seconds"] for c in merged["curves"]["peg"]["ppo"]] == [5.0, 6.0]  # file order: seeds follow
    assert list(merged["curves"]) == ["peg", "gear"] and merged["machine"] == first["machine"]
    assert [p["machine"]["device"] for p in merged["parts"]] == ["gpu: test card", "gpu: other card"]
    assert "1e+03 [1e+03, 1e+03] (1/2)" in merged["table_md"] and png.stat().st_size > 0
    assert merged["table_md"] in capsys.readouterr().out


def test_from_refuses_missing_or_foreign_files(script, tmp_path):
    with pytest.raises(SystemExit):
        script.main(["--from", str(tmp_path / "missing.json")])
    foreign = tmp_path / "foreign.json"
    foreign.write_text(json.dumps({"rows": []}))
    with pytest.raises(SystemExit):
        script.main(["--from", str(foreign)])
    with pytest.raises(SystemExit):
        script.main(["--from", str(foreign), "--target", "1.5"])
