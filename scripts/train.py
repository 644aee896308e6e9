"""Thin wrapper: `jaxrace-train` (jaxrace/cli/train.py)."""
import sys

from jaxrace.cli.train import main

if __name__ == "__main__":
    sys.exit(main())
