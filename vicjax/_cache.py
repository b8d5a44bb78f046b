"""Opt-in persistent compilation cache (MJX programs take tens of seconds to compile)."""

from __future__ import annotations

import os
from pathlib import Path

import jax


def default_cache_dir() -> Path:
    """``$VICJAX_CACHE_DIR`` or ``$XDG_CACHE_HOME/vicjax/jax`` (``~/.cache/vicjax/jax``)."""
    if os.environ.get("VICJAX_CACHE_DIR"):
        return Path(os.environ["VICJAX_CACHE_DIR"]).expanduser()
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")).expanduser()
    return base / "vicjax" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None = None, min_compile_secs: float = 1.0) -> Path:
    """Point JAX's persistent compilation cache at ``path`` (default: ``default_cache_dir()``).

    Args:
      path: cache folder; created if missing.
      min_compile_secs: only programs that took at least this long to compile are stored.

    Returns:
      The folder in use.
    """
    folder = Path(path).expanduser() if path is not None else default_cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_secs))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
