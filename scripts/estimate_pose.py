"""Thin wrapper: `jaxrace-pose` (jaxrace/cli/pose.py)."""
import sys

from jaxrace.cli.pose import main

if __name__ == "__main__":
    sys.exit(main())
