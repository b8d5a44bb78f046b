"""Import MJX once, without its note about the optional Warp backend.

MJX >= 4.1 prints ``Failed to import warp: ...`` and ``Failed to import mujoco_warp: ...``
to stdout on import when NVIDIA Warp is not installed. Warp is optional for vicjax (the
``warp`` extra; ``vicjax.sim.make_env(..., impl="warp")`` says what is missing when it is
asked for), so those two lines say nothing to a vicjax user; they are dropped here, and any
other output of the import is passed through unchanged. Modules of vicjax import
``mjx`` from here (``from vicjax._mjx import mjx``).
"""

from __future__ import annotations

import contextlib
import io
import re
import sys

_WARP_NOTE = re.compile(r"^Failed to import (mujoco_)?warp: .*$")


def _quiet_import():
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx as module
    rest = [ln for ln in buf.getvalue().splitlines() if not _WARP_NOTE.match(ln)]
    if rest:
        sys.stdout.write("\n".join(rest) + "\n")
    return module


mjx = _quiet_import()

__all__ = ["mjx"]
