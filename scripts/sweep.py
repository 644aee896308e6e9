"""Thin wrapper: `jaxrace-sweep` (jaxrace/cli/sweep.py)."""
import sys

from jaxrace.cli.sweep import main

if __name__ == "__main__":
    sys.exit(main())
