"""Exact point-to-triangle distances in float64, refining Open3D's (Embree's) float32 closest points.

Embree finds the closest triangle quickly, but its float32 closest-point arithmetic loses tens of
micrometres on long thin triangles (a 0.3 m sliver gave 21 um for a point 0.09 um off the plane).
The deviations a report prints must agree with CloudCompare to the micrometre, so the distance is
recomputed in float64 against the triangle Embree found and the triangles around it (two rings of
neighbours through shared vertices), and the nearest of those wins.
"""

from __future__ import annotations

from typing import Any

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def _closest_on_triangle(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> Any:
    """Closest point of triangle abc to p (Ericson, Real-Time Collision Detection, 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ab @ ap, ac @ ap
    if d1 <= 0.0 and d2 <= 0.0:
        return a
    bp = p - b
    d3, d4 = ab @ bp, ac @ bp
    if d3 >= 0.0 and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        return a + (d1 / (d1 - d3)) * ab
    cp = p - c
    d5, d6 = ab @ cp, ac @ cp
    if d6 >= 0.0 and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        return a + (d2 / (d2 - d6)) * ac
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        return b + ((d4 - d3) / ((d4 - d3) + (d5 - d6))) * (c - b)
    denom = 1.0 / (va + vb + vc)
    return a + ab * (vb * denom) + ac * (vc * denom)


@nb.njit(cache=True)
def refine(
    points: np.ndarray,
    seeds: np.ndarray,
    vertices: np.ndarray,
    triangles: np.ndarray,
    ring_start: np.ndarray,
    ring: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact closest points among each seed triangle's neighbourhood.

    Args:
        points: (N, 3) query points, float64.
        seeds: (N,) triangle found by the fast search for each point.
        vertices: (V, 3) float64.
        triangles: (T, 3) vertex indices.
        ring_start: (T + 1,) CSR offsets of each triangle's neighbourhood in ``ring``.
        ring: Neighbouring triangle ids (the triangle itself included).

    Returns:
        Distances (N,), closest points (N, 3), their triangles (N,), and the normal to take the sign
        from (N, 3): the closest triangle's, or where the closest point lies on an edge or vertex shared
        by several triangles the sum of their unit normals (the edge's pseudo-normal), which decides
        inside and outside correctly where one face's normal would not.
    """
    n = points.shape[0]
    dist = np.empty(n)
    closest = np.empty((n, 3))
    owner = np.empty(n, np.int64)
    sign_normal = np.zeros((n, 3))
    for i in range(n):
        best = np.inf
        s = seeds[i]
        for e in range(ring_start[s], ring_start[s + 1]):
            t = ring[e]
            q = _closest_on_triangle(
                points[i], vertices[triangles[t, 0]], vertices[triangles[t, 1]], vertices[triangles[t, 2]]
            )
            d = np.sqrt(np.sum((points[i] - q) ** 2))
            if d < best:
                best = d
                closest[i] = q
                owner[i] = t
        dist[i] = best
        for e in range(ring_start[s], ring_start[s + 1]):
            t = ring[e]
            a, b, c = vertices[triangles[t, 0]], vertices[triangles[t, 1]], vertices[triangles[t, 2]]
            q = _closest_on_triangle(points[i], a, b, c)
            if np.sum((q - closest[i]) ** 2) <= 1e-24:
                normal = np.cross(b - a, c - a)
                length = np.sqrt(np.sum(normal**2))
                if length > 0.0:
                    sign_normal[i] += normal / length
    return dist, closest, owner, sign_normal


def neighbourhoods(triangles: np.ndarray, vertex_count: int, rings: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """CSR lists of the triangles within ``rings`` shared-vertex steps of each triangle (itself included)."""
    t = len(triangles)
    tri_of_vertex: list[list[int]] = [[] for _ in range(vertex_count)]
    for index, tri in enumerate(triangles.tolist()):
        for v in tri:
            tri_of_vertex[v].append(index)
    current = [{i} for i in range(t)]
    for _ in range(rings):
        current = [{n for s in group for v in triangles[s] for n in tri_of_vertex[v]} for group in current]
    start = np.zeros(t + 1, np.int64)
    start[1:] = np.cumsum([len(g) for g in current])
    ring = np.fromiter((n for g in current for n in sorted(g)), dtype=np.int64, count=int(start[-1]))
    return start, ring
