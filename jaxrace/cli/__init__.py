"""Command-line entry points (`jaxrace-*` console scripts; scripts/ holds thin wrappers)."""
