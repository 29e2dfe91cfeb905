"""Geometry: meshes ready for distance queries, scoring a cloud against a mesh, PLY clouds."""
