"""Recordings: formats, readers, writers, drivers and the simulator."""
