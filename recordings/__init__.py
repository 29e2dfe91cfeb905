"""Recordings layer: formats, robot and camera models, geometry, drivers and capture, the simulated cell."""
