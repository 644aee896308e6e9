"""Thin wrapper: `jaxrace-evaluate` (jaxrace/cli/evaluate.py)."""
import sys

from jaxrace.cli.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
