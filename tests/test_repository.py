"""Checks of the repository as a product: its words and the direction of its imports.

- Every tracked text file states what is true now: none speaks of how the work was organised
  (work periods, tracker numbers, first-person narrative). History lives in git.
- The package's modules import one way, from the pytrees up to the command line
  (:data:`LAYERS`), with no cycle, also through imports made inside functions; and each
  module imports on its own in a fresh set of ``vicjax`` modules.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

from _scripts import load_benchmark

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "vicjax"

# Words of the development process (this file, which spells them out as examples, is not scanned).
_SES = "ses" + "sion"
FORBIDDEN = {
    "a work period": re.compile(r"(?i)\b" + _SES + r"s?\b"),
    "a tracker number": re.compile(r"(?i)\b(?:issue|ticket|pull request|pr)s?\s*#\s*\d+|\(#\d+\)"),
    # lower-case pronouns anywhere; capitalised ones only where prose follows (``My`` is also a moment)
    "first person": re.compile(r"\b(?:we|our|my)\b|\b(?:We|Our)\b|\bMy\s+(?!and\b|or\b)[a-z]|(?<!Table )\bI(?:'m|'ve|'d)?\s+"
                               r"(?:am|was|ran|run|tried|try|found|measured|think|saw|see|used|use|kept|keep|have|had|"
                               r"will|would|could|did|do|made|wrote|chose|left)\b"),
}
TEXT_SUFFIXES = {".py", ".md", ".txt", ".toml", ".cfg", ".ini", ".json", ".jsonl", ".ipynb", ".xml", ".sh",
                 ".c", ".h", ".yml", ".yaml", ""}


def _tracked_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
        names = [n for n in out.decode().split("\0") if n]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout (e.g. an sdist): every file
        names = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*") if p.is_file() and ".git" not in p.parts]
    return [ROOT / n for n in names if (ROOT / n).suffix in TEXT_SUFFIXES and (ROOT / n).is_file()]


def test_no_development_process_words_in_tracked_files():
    hits = []
    for path in _tracked_files():
        if path == Path(__file__).resolve():
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for lineno, line in enumerate(text.splitlines(), 1):
            for what, pattern in FORBIDDEN.items():
                m = pattern.search(line)
                if m:
                    hits.append(f"{path.relative_to(ROOT)}:{lineno}: {what} ({m.group(0)!r}): {line.strip()[:120]}")
    assert not hits, ("say what is true now, and leave how it came about to git history:\n"
                      + "\n".join(hits[:50]) + (f"\n... and {len(hits) - 50} more" if len(hits) > 50 else ""))


def test_the_words_check_finds_each_kind_of_word():
    assert FORBIDDEN["a work period"].search("as measured in " + _SES + " 12")
    tracker = FORBIDDEN["a tracker number"]
    assert tracker.search("see ticket " + "#" + "5") and tracker.search("(" + "#" + "12)")
    for prose in ("We ran it", "as we read it", "our target", "My runs", "I tried that"):
        assert FORBIDDEN["first person"].search(prose), prose
    for fine in ("K: [T, dU, dX]", "``[I]`` sample success", "ours: iLQG + operational-space force control",
                 "color='#1f77b4'", "I = np.eye(3)", "mysession_id",
                 "the reduced Table I run on peg", "Mx, My, Mz [N m]",
                 "My [N m]", "x ~ N(0, I) and I - J^T J"):
        assert not any(p.search(fine) for p in FORBIDDEN.values()), fine


# --------------------------------------------------------------------------- import direction

#: The package's layers, lowest first: a module may import modules of its own layer or lower,
#: never higher. Within a layer the imports must not form a cycle.
LAYERS = (
    # pytrees, the environment contract, private helpers
    ("vicjax.types", "vicjax._xla", "vicjax._cache", "vicjax._checks", "vicjax._linalg", "vicjax._lapack",
     "vicjax._mjx"),
    # numerics
    ("vicjax._riccati", "vicjax._riccati_pallas", "vicjax.gmm", "vicjax.dynamics", "vicjax.cost", "vicjax.policy",
     "vicjax.ilqg", "vicjax.control"),
    # environments
    ("vicjax.envs", "vicjax.envs.linear", "vicjax.sim", "vicjax.sim.tasks", "vicjax.sim.build", "vicjax.sim.gearset",
     "vicjax.sim.env", "vicjax.sim.scripted", "vicjax.sim.native", "vicjax.sim.rl"),
    # the train step and the batch axes over devices
    ("vicjax.mdgps", "vicjax.sharding"),
    # jobs, runs and their files
    ("vicjax.config", "vicjax.jobs", "vicjax.stats", "vicjax.rundir", "vicjax.plots", "vicjax.run", "vicjax.render"),
    # the paper's tables
    ("vicjax.experiments",),
    # the command line
    ("vicjax.cli",),
)
RANK = {m: i for i, layer in enumerate(LAYERS) for m in layer}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The package modules ``name`` imports anywhere in its source (module level or inside functions)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(up + ([base] if base else []))
            targets = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name and t != "vicjax":
                found.add(t)
    return found


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    return {m: _imports(m, p, known) for m, p in mods.items() if m != "vicjax"}


def test_every_module_has_a_layer():
    missing = sorted(set(_graph()) - set(RANK))
    assert not missing, f"add these modules to tests/test_repository.py LAYERS: {missing}"


def test_imports_run_one_way():
    graph = _graph()
    upward = [f"{m} (layer {RANK[m]}) imports {d} (layer {RANK[d]})"
              for m, deps in sorted(graph.items()) for d in sorted(deps)
              if m in RANK and d in RANK and RANK[d] > RANK[m]]
    assert not upward, "imports must run from the pytrees up to the command line:\n" + "\n".join(upward)


def test_no_import_cycles():
    graph = _graph()
    state: dict[str, int] = {}
    cycles = []

    def visit(m, stack):
        state[m] = 1
        for d in sorted(graph.get(m, ())):
            if d == m.rpartition(".")[0]:  # a submodule importing its package's __init__ is its parent, not a cycle
                continue
            if state.get(d) == 1:
                cycles.append(" -> ".join(stack[stack.index(d):] + [d]) if d in stack else f"{m} -> {d}")
            elif not state.get(d):
                visit(d, stack + [d])
        state[m] = 2

    for m in sorted(graph):
        if not state.get(m):
            visit(m, [m])
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_import_walker_sees_function_local_and_relative_imports(tmp_path):
    pkg = tmp_path / "vicjax"
    (pkg / "sim").mkdir(parents=True)
    (pkg / "sim" / "a.py").write_text("def f():\n    from vicjax.sim import b\n    from . import c\n")
    path = pkg / "sim" / "a.py"
    known = {"vicjax.sim.a", "vicjax.sim.b", "vicjax.sim.c", "vicjax.sim"}
    assert _imports("vicjax.sim.a", path, known) == {"vicjax.sim", "vicjax.sim.b", "vicjax.sim.c"}


def test_each_module_imports_alone():
    """Each module imports with no other ``vicjax`` module loaded before it (one interpreter,
    the package's modules dropped from ``sys.modules`` between imports)."""
    names = sorted(m for m in _modules() if m != "vicjax")
    code = (
        "import importlib, sys, traceback\n"
        "import vicjax\n"
        f"failed = []\nfor name in {names!r}:\n"
        "    for k in [k for k in sys.modules if k.startswith('vicjax.')]:\n"
        "        del sys.modules[k]\n"
        "    try:\n        importlib.import_module(name)\n"
        "    except Exception:\n        failed.append(name + ': ' + traceback.format_exc(limit=3))\n"
        "print('\\n'.join(failed))\nsys.exit(1 if failed else 0)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr


def _tracked(*patterns: str) -> list[Path]:
    out = subprocess.run(["git", "ls-files", *patterns], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return [ROOT / line for line in out.splitlines() if line]


def test_every_stored_result_is_cited_and_every_benchmark_file_renders():
    """Each file (or run directory) in ``benchmarks/results/`` is named by a tracked document or
    script outside it, and ``benchmarks/report.py`` renders each benchmark file it knows."""
    report = load_benchmark("report")
    results = ROOT / "benchmarks" / "results"
    stored = sorted({p.relative_to(results).parts[0] for p in _tracked("benchmarks/results")})
    texts = "\n".join(p.read_text(errors="replace") for p in _tracked("*.md", "*.py", "*.sh", "*.ipynb")
                      if results not in p.parents)
    assert [name for name in stored if name not in texts] == []
    rendered = 0
    for name in stored:
        if any(name.startswith(k) for k in report.KINDS):
            assert report.report(results / name).startswith(f"#### `{name}`")
            rendered += 1
    assert rendered >= 20


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-v"]))
