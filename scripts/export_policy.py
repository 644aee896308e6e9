"""Thin wrapper: `jaxrace-export` (jaxrace/cli/export.py)."""
import sys

from jaxrace.cli.export import main

if __name__ == "__main__":
    sys.exit(main())
