"""Thin wrapper: `jaxrace-raceline` (jaxrace/cli/raceline.py)."""
import sys

from jaxrace.cli.raceline import main

if __name__ == "__main__":
    sys.exit(main())
