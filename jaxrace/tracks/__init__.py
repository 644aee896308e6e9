"""Tracks on the host: maps, CSV formats, centerlines, racelines, the generator and the registry."""
