"""Appearance symmetries of an object, and the rotation error up to them (BOP's symmetry-aware error).

Many real objects look the same under some rotations (a plain bottle about its axis, a box under
half turns). A rotation S is an appearance symmetry when the coloured surface maps onto itself:
surface samples turned by S about their centroid land on the surface (99 % of them within
``distance_tol`` of the longest side 1) with the same colour (within ``colour_tol``). Candidates are the turns by
360/n degrees (n = 2, 3, 4, 6, 36) about each principal axis of the samples; 36 passing turns about
one axis stand for a continuous symmetry (answers within 5 degrees of one of them count as it).

A pair's answer is then also right up to the object's symmetries: with A the reference camera's
rotation (world to camera, its in-plane turn folded in), each S gives the equally valid
dR_S = A S^T A^T dR, and the error up to symmetries is the least angle to any of them.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import trimesh
from scipy.spatial import cKDTree

TURNS = (2, 3, 4, 6, 36)
# Share of the surface that must map onto itself: a thin part (a teapot's spout, a mug's handle) is a few
# per cent of the area and must still break the symmetry, so 90 % would be far too lenient.
COVERAGE = 0.99


def coloured_samples(parts: Sequence[trimesh.Trimesh], count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) surface points and (N, 3) colours in [0, 1], over the parts in proportion to their area."""
    areas = np.array([p.area for p in parts])
    counts = np.maximum(1, np.round(count * areas / areas.sum()).astype(int))
    points, colours = [], []
    for i, (part, n) in enumerate(zip(parts, counts)):
        try:
            xyz, _, rgba = trimesh.sample.sample_surface(part, int(n), sample_color=True, seed=seed + i)
            rgb = np.asarray(rgba, dtype=np.float64)[:, :3] / 255.0
        except (AttributeError, ValueError, IndexError):  # a visual without colours: geometry alone
            xyz, _ = trimesh.sample.sample_surface(part, int(n), seed=seed + i)
            rgb = np.full((len(xyz), 3), 0.5)
        points.append(np.asarray(xyz))
        colours.append(rgb)
    return np.concatenate(points), np.concatenate(colours)


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


class Surface:
    """Dense coloured samples of an object (centred on their centroid) and a sparse probe of them."""

    def __init__(self, parts: Sequence[trimesh.Trimesh], count: int, probe: int, seed: int):
        points, self.colours = coloured_samples(parts, count, seed)
        self.centre = points.mean(axis=0)
        self.points = points - self.centre
        self.tree = cKDTree(self.points)
        step = max(1, len(points) // probe)
        self.probe, self.probe_colours = self.points[::step], self.colours[::step]

    def maps_onto_itself(self, S: np.ndarray, distance_tol: float, colour_tol: float) -> bool:
        """Whether the probe turned by S lands on the surface (99 % of it) with its colour."""
        distance, nearest = self.tree.query(self.probe @ S.T)
        if np.quantile(distance, COVERAGE) > distance_tol:
            return False
        mismatch = np.abs(self.colours[nearest] - self.probe_colours).max(axis=1)
        return float(np.quantile(mismatch, COVERAGE)) <= colour_tol


def appearance_symmetries(parts: trimesh.Trimesh | Sequence[trimesh.Trimesh], count: int = 20000, probe: int = 1000,
                          seed: int = 0, distance_tol: float = 0.025, colour_tol: float = 0.1) -> np.ndarray:
    """(S, 3, 3) rotations (world axes) under which the coloured surface looks the same; the identity first."""
    surface = Surface([parts] if isinstance(parts, trimesh.Trimesh) else list(parts), count, probe, seed)
    _, axes = np.linalg.eigh(np.cov(surface.points.T))  # principal axes (columns)
    found = [np.eye(3)]
    for axis in axes.T:
        for n in TURNS:
            turns = [axis_rotation(axis, 2 * np.pi * k / n) for k in range(1, n)]
            if all(surface.maps_onto_itself(S, distance_tol, colour_tol) for S in turns):  # all() stops at a miss
                found += turns
    return unique_rotations(np.stack(found))


def unique_rotations(rotations: np.ndarray, tol_deg: float = 1.0) -> np.ndarray:
    kept = []
    for R in rotations:
        if all(angle_deg(R, K) > tol_deg for K in kept):
            kept.append(R)
    return np.stack(kept)


def angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1))))


def symmetric_error_deg(dR_pred: np.ndarray, dR_gt: np.ndarray, R_ref: np.ndarray, symmetries: np.ndarray) -> float:
    """The least angle between ``dR_pred`` and any dR_S = R_ref S^T R_ref^T dR_gt (S of ``symmetries``)."""
    candidates = R_ref @ symmetries.transpose(0, 2, 1) @ R_ref.T @ dR_gt  # (S, 3, 3)
    cos = (np.einsum("sij,ij->s", candidates, dR_pred) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))).min())
