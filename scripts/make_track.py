"""Thin wrapper: `jaxrace-track` (jaxrace/cli/track.py)."""
import sys

from jaxrace.cli.track import main

if __name__ == "__main__":
    sys.exit(main())
