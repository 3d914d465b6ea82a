"""Where numba keeps the service's compiled kernels: a writable user cache directory.

numba's ``cache=True`` writes next to the sources (``__pycache__``) and falls back elsewhere
only when that is not writable; on a vehicle image whose install directory is read-only every
start then compiled the kernels again (9-16 s to the first setpoint). ``fts-guidance`` sets
``NUMBA_CACHE_DIR`` before numba is imported (numba reads it once, at import):

- ``NUMBA_CACHE_DIR`` already set (even to a read-only directory): left alone, the operator's;
- else ``$XDG_CACHE_HOME/fts-guidance/numba``, or ``~/.cache/fts-guidance/numba``.

``fts-guidance --warm-cache`` fills that directory (``guidance.service.warm``) so that an image
built with a read-only install runs the warm-up once (at build time, or on first boot) and every
start after it loads the kernels from the cache. docs/service.md ("Start-up and the numba cache")
says why this rather than ahead-of-time compilation.

Imports nothing but the standard library: it must run before anything imports numba.
"""

from __future__ import annotations

import os
import sys
from collections.abc import MutableMapping
from pathlib import Path

ENV = "NUMBA_CACHE_DIR"


def default_cache_dir(env: MutableMapping[str, str] | None = None) -> Path:
    """``$XDG_CACHE_HOME/fts-guidance/numba``, else ``~/.cache/fts-guidance/numba``."""
    env = os.environ if env is None else env
    base = env.get("XDG_CACHE_HOME") or ""
    root = Path(base) if base and Path(base).is_absolute() else Path.home() / ".cache"
    return root / "fts-guidance" / "numba"


def configure(env: MutableMapping[str, str] | None = None) -> tuple[str | None, str]:
    """Set ``NUMBA_CACHE_DIR`` to the default unless it is set already; returns (the directory
    or None, a sentence for the log). Never raises: a cache directory that cannot be made
    leaves numba's own default (the kernels then compile at start, slower, still correct).
    Too late once numba is imported (then nothing is changed, and the sentence says so)."""
    env = os.environ if env is None else env
    given = env.get(ENV)
    if given:
        return given, f"numba cache {given} ({ENV})"
    if "numba" in sys.modules:
        return None, "numba cache: numba already imported, its own default kept"
    path = default_cache_dir(env)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return None, f"numba cache {path} cannot be made ({exc}): numba's own default kept"
    env[ENV] = str(path)
    return str(path), f"numba cache {path} (default; set {ENV} to move it)"
