"""``vicjax.sim``'s modules depend on each other one way: tasks / build -> gearset -> env -> scripted.

Read from the source (every ``import`` statement, at any depth, so a function-local import
counts too): each module imports only modules before it in :data:`ORDER`, and no module
imports a private (underscore) name of another vicjax module.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import vicjax

SIM = Path(vicjax.__file__).parent / "sim"
ORDER = ["vicjax.sim.tasks", "vicjax.sim.build", "vicjax.sim.gearset", "vicjax.sim.env", "vicjax.sim.scripted"]


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """``(module, names)`` of every import statement of ``path`` (names empty for ``import m``)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.append((node.module, [a.name for a in node.names]))
    return out


def _targets(module: str, names: list[str]) -> set[str]:
    """The vicjax.sim modules an import statement reaches (``from vicjax.sim import gearset`` too)."""
    hit = {module} if module in ORDER else set()
    if module == "vicjax.sim":
        hit |= {f"vicjax.sim.{n}" for n in names if f"vicjax.sim.{n}" in ORDER}
    return hit


@pytest.mark.parametrize("module", ORDER)
def test_sim_modules_import_only_modules_before_them(module):
    path = SIM / (module.rsplit(".", 1)[1] + ".py")
    allowed = set(ORDER[: ORDER.index(module)])
    for mod, names in _imports(path):
        bad = _targets(mod, names) - allowed
        assert not bad, f"{module} imports {sorted(bad)}: only {sorted(allowed) or 'none of them'} may be imported there"


@pytest.mark.parametrize("path", sorted(SIM.glob("*.py")), ids=lambda p: p.name)
def test_no_private_names_across_modules(path):
    for mod, names in _imports(path):
        if mod.startswith("vicjax"):
            private = [n for n in names if n.startswith("_")]
            assert not private, f"{path.name} imports private {private} from {mod}"
