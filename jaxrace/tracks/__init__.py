"""Tracks on the host: maps, CSV formats, centerlines, racelines, the generator and the registry."""

from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    """Root of the on-disk caches (made tracks, pools): $JAXRACE_CACHE or ~/.cache/jaxrace."""
    return Path(os.environ.get("JAXRACE_CACHE", Path.home() / ".cache" / "jaxrace"))
