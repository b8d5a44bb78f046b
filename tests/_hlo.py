"""Reading lowered StableHLO text in tests."""

from __future__ import annotations

import re

_PRECISION = re.compile(r"precision = \[(\w+), (\w+)\]")


def dot_precisions(hlo_text: str) -> list:
    """The ``(lhs, rhs)`` precision pair of every ``stablehlo.dot_general`` in ``hlo_text``
    (``None`` for one without a precision attribute), in program order; at least one."""
    dots = [ln for ln in hlo_text.splitlines() if "stablehlo.dot_general" in ln]
    assert dots, "no dot_general in the lowered program"
    return [m.groups() if (m := _PRECISION.search(ln)) else None for ln in dots]
