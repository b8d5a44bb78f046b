"""The notebooks' conventions and the test command that executes them (no kernel started here).

The notebooks themselves are executed by the test command (``pytest ... --nbmake ... tests
notebooks``, README "Run the tests", also ``.ci/run``) in their small setting. These checks read
the files only: CI runs exactly the README's command, that command executes the notebooks, each
notebook has one parameter cell whose default is the small setting, and the committed outputs
ran top to bottom without errors, with small-setting numbers labelled as such.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def _readme_test_command() -> str:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"Run the tests:\s*```bash\n(.*?)\n```", text, re.S)
    assert block, "README.md has no 'Run the tests:' bash block"
    (line,) = [ln for ln in block.group(1).splitlines() if ln.strip()]
    return line.strip()


def test_ci_runs_exactly_the_readme_test_command_and_it_executes_the_notebooks():
    cmd = _readme_test_command()
    ci = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    assert ci[-1] == cmd
    assert "pip install -e \".[dev]\"" in cmd
    pytest_args = cmd.split("&& pytest", 1)[1].split()
    assert "--nbmake" in pytest_args and "tests" in pytest_args and "notebooks" in pytest_args
    assert '"not' in pytest_args and 'slow"' in pytest_args
    deps = (ROOT / "pyproject.toml").read_text().split("dev = [", 1)[1].split("]", 1)[0]
    assert "nbmake" in deps  # the dev extra installs the plugins the command needs
    if "-n" in pytest_args:
        assert "pytest-xdist" in deps


def test_there_are_the_four_notebooks():
    names = [p.name for p in NOTEBOOKS]
    for prefix in ("01_quickstart", "02_inside_the_cstep", "03_table1", "04_generalisation"):
        assert any(n.startswith(prefix) for n in names), (prefix, names)


def _load(path: Path) -> dict:
    return json.loads(path.read_text())


def _src(cell) -> str:
    return "".join(cell["source"]) if isinstance(cell["source"], list) else cell["source"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_one_parameter_cell_defaulting_to_the_small_setting(path):
    nb = _load(path)
    params = [c for c in nb["cells"] if "parameters" in c.get("metadata", {}).get("tags", [])]
    assert len(params) == 1, f"{path.name}: {len(params)} cells tagged 'parameters'"
    src = _src(params[0])
    assert 'FULL = os.environ.get("VICJAX_NOTEBOOK_FULL", "0") == "1"' in src
    # nothing before it decides the setting
    first_code = next(c for c in nb["cells"] if c["cell_type"] == "code")
    assert first_code is params[0]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_outputs_ran_top_to_bottom_without_errors(path):
    nb = _load(path)
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    counts = [c.get("execution_count") for c in code]
    assert counts == list(range(1, len(code) + 1)), f"{path.name}: not executed in order top to bottom: {counts}"
    for c in code:
        for o in c.get("outputs", []):
            assert o.get("output_type") != "error", f"{path.name}: {o.get('ename')}: {o.get('evalue')}"


@pytest.mark.parametrize("stem", ["03_table1", "04_generalisation"])
def test_small_setting_numbers_are_labelled(stem):
    """The tables and plots of a small-setting run say so; a full-setting run says that instead."""
    (path,) = [p for p in NOTEBOOKS if p.stem == stem]
    outputs = []
    for c in _load(path)["cells"]:
        for o in c.get("outputs", []):
            outputs.append("".join(o.get("text", "")) + "".join(o.get("data", {}).get("text/markdown", "")))
    text = "\n".join(outputs)
    small = "SMALL SETTING" in text
    assert small != ("full setting:" in text), "outputs must be labelled as exactly one of small / full setting"
    if small:
        # every table is labelled: the small run's own, or a committed measured run (notebook 03 shows
        # benchmarks/results/table1_*.json under "MEASURED RUN <file>")
        tables = [t for t in outputs if "| " in t and "paper" in t]
        assert any("SMALL SETTING" in t for t in tables), "no labelled small-setting table"
        assert all("SMALL SETTING" in t or "MEASURED RUN" in t for t in tables), "a table without its label"
        assert "not the paper's" in text


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebooks_use_the_persistent_compile_cache(path):
    """nbmake kernels do not load tests/conftest.py: each notebook turns the cache on itself
    (``vicjax.enable_compilation_cache()``, directly or through ``cli.train_main``), which reads
    ``$VICJAX_CACHE_DIR`` from the kernel's environment (inherited from pytest: ``.ci/run`` sets it)."""
    code = "\n".join(_src(c) for c in _load(path)["cells"] if c["cell_type"] == "code")
    first_jax_work = min(i for i in (code.find("cli.train_main("), code.find("jax.jit"), code.find("@jax.jit"),
                                     code.find("run_experiments(")) if i >= 0)
    enables = [i for i in (code.find("vicjax.enable_compilation_cache()"), code.find("cli.train_main(")) if i >= 0]
    assert enables, f"{path.name}: never enables the persistent compile cache"
    enable = min(enables)
    assert enable <= first_jax_work, f"{path.name}: compiles before enabling the persistent cache"


def test_longest_first_order_names_files_that_are_run():
    """conftest.LONGEST_FIRST (the test command's file order) names files of the test command."""
    import conftest

    assert len(set(conftest.LONGEST_FIRST)) == len(conftest.LONGEST_FIRST)
    for path in conftest.LONGEST_FIRST:
        assert (ROOT / path).is_file(), f"conftest.LONGEST_FIRST names {path}, which does not exist"
        assert path.split("/")[0] in _readme_test_command().split(), path
