"""The embedded procedural mesh set: parametric families of real object categories.

Every category is a function ``build_<category>(rng) -> list[Part]`` that draws at least
three continuous shape parameters and some optional parts from ``rng``, so objects of one
category share structure but differ in proportion and detail. Colouring happens after
normalisation (:func:`make_object`): each part takes a colour from a seeded per-object
palette, modulated by two linear gradients along random directions and a stripe pattern.
Two non-parallel gradients are invariant under no rotation but the identity, which is what
makes every object free of rotational symmetry in shape plus appearance.
"""
from __future__ import annotations

import colorsys
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import trimesh
from pipeline.seeds import object_rng, stable_int

Rng = np.random.Generator

# Longest triangle edge after normalisation: fine enough for the vertex-colour pattern
# to read as texture, coarse enough to keep a GLB around 100 kB.
MAX_EDGE = 0.09
SECTIONS = 20


@dataclass
class Part:
    """One primitive of an object and the palette slot that colours it."""

    mesh: trimesh.Trimesh
    colour_slot: int


# --- primitives --------------------------------------------------------------------------

def box(extents, centre) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(centre))


def rod(start, end, radius: float) -> trimesh.Trimesh:
    """A cylinder from ``start`` to ``end``."""
    return trimesh.creation.cylinder(radius=radius, segment=[start, end], sections=SECTIONS)


def ball(radius: float, centre, scale=(1.0, 1.0, 1.0)) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    mesh.apply_scale(scale)
    mesh.apply_translation(centre)
    return mesh


def cone(radius: float, height: float, base_centre, flip: bool = False) -> trimesh.Trimesh:
    mesh = trimesh.creation.cone(radius=radius, height=height, sections=SECTIONS)
    if flip:
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi, [1, 0, 0]))
    mesh.apply_translation(base_centre)
    return mesh


def ring(major: float, minor: float, centre, axis=(0, 0, 1), arc: float = 2 * np.pi, facing=None) -> trimesh.Trimesh:
    """A torus around ``axis``, or the ``arc`` radians of it centred on direction ``facing``."""
    mesh = trimesh.creation.torus(major_radius=major, minor_radius=minor, major_sections=SECTIONS,
                                  minor_sections=10)
    mesh.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], axis))
    if arc < 2 * np.pi - 1e-6:
        facing = np.asarray(facing, dtype=float)
        side = np.cross(np.asarray(axis, dtype=float), facing)
        angles = np.arctan2(mesh.vertices @ side, mesh.vertices @ facing)
        keep = np.all(np.abs(angles[mesh.faces]) <= arc / 2, axis=1)
        mesh.update_faces(keep)
        mesh.remove_unreferenced_vertices()
    mesh.apply_translation(centre)
    return mesh


def rotated(mesh: trimesh.Trimesh, angle: float, axis, point=(0, 0, 0)) -> trimesh.Trimesh:
    mesh.apply_transform(trimesh.transformations.rotation_matrix(angle, axis, point))
    return mesh


# --- categories (z is up, x is the object's front-to-back axis) ---------------------------

def build_mug(rng: Rng) -> list[Part]:
    radius, height = rng.uniform(0.28, 0.45), rng.uniform(0.55, 1.0)
    handle_size, handle_thickness = rng.uniform(0.16, 0.26), rng.uniform(0.035, 0.06)
    parts = [Part(rod([0, 0, 0], [0, 0, height], radius), 0),
             Part(ring(handle_size, handle_thickness, [radius * 0.97, 0, height * rng.uniform(0.4, 0.6)],
                       axis=(0, 1, 0), arc=np.pi, facing=(1, 0, 0)), 1)]
    if rng.random() < 0.5:  # a coloured band
        z = height * rng.uniform(0.2, 0.8)
        parts.append(Part(rod([0, 0, z], [0, 0, z + height * 0.12], radius * 1.03), 2))
    return parts


def build_chair(rng: Rng) -> list[Part]:
    width, depth = rng.uniform(0.4, 0.6), rng.uniform(0.4, 0.6)
    seat_z, back_h, leg_r = rng.uniform(0.4, 0.6), rng.uniform(0.3, 0.7), rng.uniform(0.02, 0.04)
    parts = [Part(box([depth, width, 0.05], [0, 0, seat_z]), 0),
             Part(box([0.05, width, back_h], [-depth / 2, 0, seat_z + back_h / 2]), 1)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (depth / 2 - leg_r), sy * (width / 2 - leg_r)
            parts.append(Part(rod([x, y, 0], [x, y, seat_z], leg_r), 2))
    if rng.random() < 0.5:  # armrests
        for sy in (-1, 1):
            parts.append(Part(box([depth * 0.8, 0.04, 0.04], [0, sy * width / 2, seat_z + 0.2]), 3))
    return parts


def build_table(rng: Rng) -> list[Part]:
    length, width, height = rng.uniform(0.8, 1.4), rng.uniform(0.4, 0.8), rng.uniform(0.5, 0.8)
    leg_r = rng.uniform(0.02, 0.05)
    parts = [Part(box([length, width, 0.05], [0, 0, height]), 0)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (length / 2 - 0.06), sy * (width / 2 - 0.06)
            parts.append(Part(rod([x, y, 0], [x, y, height], leg_r), 1))
    if rng.random() < 0.5:  # a lower shelf
        parts.append(Part(box([length * 0.9, width * 0.9, 0.03], [0, 0, height * 0.3]), 2))
    if rng.random() < 0.5:  # a drawer on one side
        parts.append(Part(box([length * 0.3, 0.04, 0.1], [length * 0.2, width / 2, height - 0.08]), 3))
    return parts


def build_lamp(rng: Rng) -> list[Part]:
    base_r, pole_h, shade_r = rng.uniform(0.15, 0.3), rng.uniform(0.6, 1.2), rng.uniform(0.15, 0.3)
    lean = rng.uniform(0.1, 0.35) * pole_h
    top = np.array([lean, 0, pole_h])
    parts = [Part(rod([0, 0, 0], [0, 0, 0.05], base_r), 0),
             Part(rod([0, 0, 0.05], top, 0.02), 1),
             Part(cone(shade_r, shade_r * 1.2, top + [0, 0, -shade_r * 0.9]), 2)]
    if rng.random() < 0.5:  # a switch knob on the base
        parts.append(Part(box([0.06, 0.04, 0.04], [base_r * 0.6, base_r * 0.3, 0.07]), 3))
    return parts


def build_car(rng: Rng) -> list[Part]:
    length, width, height = rng.uniform(0.9, 1.3), rng.uniform(0.4, 0.55), rng.uniform(0.2, 0.3)
    cabin, wheel_r = rng.uniform(0.4, 0.6), rng.uniform(0.08, 0.13)
    parts = [Part(box([length, width, height], [0, 0, wheel_r + height / 2]), 0),
             Part(box([length * cabin, width * 0.85, height * 0.8],
                      [-length * 0.1, 0, wheel_r + height * 1.4]), 1)]
    for x in (-length * 0.33, length * 0.33):
        for sy in (-1, 1):
            parts.append(Part(rod([x, sy * width / 2, wheel_r], [x, sy * (width / 2 + 0.06), wheel_r],
                                  wheel_r), 2))
    if rng.random() < 0.5:  # rear spoiler
        parts.append(Part(box([0.08, width, 0.03], [-length / 2, 0, wheel_r + height + 0.08]), 3))
    parts.append(Part(box([0.02, width * 0.6, height * 0.3], [length / 2, 0, wheel_r + height * 0.5]), 4))
    return parts


def build_airplane(rng: Rng) -> list[Part]:
    length, radius = rng.uniform(1.0, 1.6), rng.uniform(0.06, 0.12)
    span, chord, tail_h = rng.uniform(0.8, 1.5), rng.uniform(0.15, 0.3), rng.uniform(0.15, 0.3)
    parts = [Part(rod([-length / 2, 0, 0], [length / 2, 0, 0], radius), 0),
             Part(cone(radius, radius * 3, [length / 2, 0, 0]).apply_transform(
                 trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0], [length / 2, 0, 0])), 1),
             Part(box([chord, span, 0.03], [length * 0.05, 0, 0]), 2),
             Part(box([chord * 0.6, span * 0.35, 0.02], [-length / 2 + chord * 0.3, 0, 0]), 2),
             Part(box([chord * 0.6, 0.02, tail_h], [-length / 2 + chord * 0.3, 0, tail_h / 2]), 3)]
    if rng.random() < 0.6:  # engines under the wings
        for sy in (-1, 1):
            y = sy * span * 0.25
            parts.append(Part(rod([0.1, y, -0.07], [0.3, y, -0.07], radius * 0.5), 4))
    return parts


def build_bench(rng: Rng) -> list[Part]:
    length, depth, height = rng.uniform(1.0, 1.6), rng.uniform(0.3, 0.45), rng.uniform(0.35, 0.5)
    slats = int(rng.integers(2, 5))
    parts = []
    for i in range(slats):
        y = (i + 0.5) / slats * depth - depth / 2
        parts.append(Part(box([length, depth / slats * 0.8, 0.04], [0, y, height]), i % 2))
    for x in (-length * 0.42, length * 0.42):
        parts.append(Part(box([0.05, depth, height], [x, 0, height / 2]), 2))
    if rng.random() < 0.6:  # backrest
        back_h = rng.uniform(0.2, 0.4)
        parts.append(Part(box([length, 0.04, back_h], [0, -depth / 2, height + back_h / 2 + 0.05]), 3))
    return parts


def build_shelf(rng: Rng) -> list[Part]:
    width, height, depth = rng.uniform(0.5, 1.0), rng.uniform(0.8, 1.6), rng.uniform(0.25, 0.4)
    boards = int(rng.integers(3, 6))
    parts = [Part(box([depth, 0.03, height], [0, sy * width / 2, height / 2]), 0) for sy in (-1, 1)]
    for i in range(boards):
        parts.append(Part(box([depth, width, 0.03], [0, 0, i * height / (boards - 1)]), 1 + i % 2))
    if rng.random() < 0.6:  # back panel
        parts.append(Part(box([0.02, width, height], [-depth / 2, 0, height / 2]), 3))
    parts.append(Part(box([depth * 0.5, width * 0.2, height / (boards - 1) * 0.5],
                          [0, width * rng.uniform(-0.3, 0.3), height / (boards - 1) * 0.25 + 0.02]), 4))
    return parts


def build_teapot(rng: Rng) -> list[Part]:
    radius, squash = rng.uniform(0.3, 0.45), rng.uniform(0.6, 0.9)
    spout_len, handle = rng.uniform(0.25, 0.45), rng.uniform(0.12, 0.2)
    z = radius * squash
    parts = [Part(ball(radius, [0, 0, z], (1, 1, squash)), 0),
             Part(rod([radius * 0.8, 0, z * 0.8], [radius + spout_len, 0, z * 1.5], 0.04), 1),
             Part(ring(handle, 0.03, [-radius * 0.9, 0, z], axis=(0, 1, 0), arc=np.pi * 1.1, facing=(-1, 0, 0)), 2)]
    if rng.random() < 0.7:  # lid with a knob
        parts.append(Part(rod([0, 0, 2 * z - 0.02], [0, 0, 2 * z + 0.03], radius * 0.45), 3))
        parts.append(Part(ball(0.05, [0, 0, 2 * z + 0.07]), 4))
    return parts


def build_hammer(rng: Rng) -> list[Part]:
    handle_len, head_len, head_w = rng.uniform(0.7, 1.1), rng.uniform(0.25, 0.4), rng.uniform(0.06, 0.1)
    parts = [Part(rod([0, 0, 0], [0, 0, handle_len], rng.uniform(0.025, 0.04)), 0),
             Part(box([head_len, head_w, head_w], [head_len * 0.1, 0, handle_len]), 1),
             Part(rod([head_len * 0.6, 0, handle_len], [head_len * 0.75, 0, handle_len], head_w * 0.6), 2)]
    if rng.random() < 0.6:  # a claw on the back
        parts.append(Part(rotated(box([head_len * 0.4, head_w * 0.5, head_w * 0.3],
                                      [-head_len * 0.5, 0, handle_len - 0.03]),
                                  0.5, [0, 1, 0], [-head_len * 0.4, 0, handle_len]), 3))
    parts.append(Part(rod([0, 0, 0], [0, 0, handle_len * 0.3], 0.045), 4))  # grip
    return parts


def build_guitar(rng: Rng) -> list[Part]:
    lower, upper, neck_len = rng.uniform(0.2, 0.3), rng.uniform(0.14, 0.22), rng.uniform(0.5, 0.8)
    thick = rng.uniform(0.06, 0.1)
    parts = [Part(ball(lower, [0, 0, 0], (1, 1, thick / lower)), 0),
             Part(ball(upper, [lower + upper * 0.6, 0, 0], (1, 1, thick / upper)), 0),
             Part(box([neck_len, 0.06, 0.03], [lower + upper + neck_len / 2, 0, thick * 0.5]), 1),
             Part(box([0.14, 0.09, 0.03], [lower + upper + neck_len + 0.07, 0.02, thick * 0.5]), 2),
             Part(box([0.05, lower * 0.8, 0.02], [-lower * 0.45, 0, thick]), 3)]
    if rng.random() < 0.6:  # sound hole ring
        parts.append(Part(ring(upper * 0.4, 0.015, [lower * 0.6, 0, thick]), 4))
    return parts


def build_desk_fan(rng: Rng) -> list[Part]:
    base_r, pole_h, blade_len = rng.uniform(0.15, 0.25), rng.uniform(0.4, 0.7), rng.uniform(0.2, 0.35)
    tilt = rng.uniform(0.0, 0.4)
    blades = int(rng.integers(3, 6))
    hub = np.array([0.05, 0, pole_h])
    parts = [Part(box([base_r * 2.2, base_r * 1.6, 0.05], [0, 0, 0.025]), 0),
             Part(rod([0, 0, 0.05], [0, 0, pole_h], 0.025), 1),
             Part(rod([-0.1, 0, pole_h], [0.05, 0, pole_h], 0.07), 2)]
    for i in range(blades):
        angle = 2 * np.pi * i / blades
        blade = box([0.015, blade_len, 0.07], [0.07, blade_len / 2, 0])
        blade = rotated(blade, 0.3, [0, 1, 0], [0.07, 0, 0])
        blade = rotated(blade, angle, [1, 0, 0])
        blade.apply_translation(hub)
        parts.append(Part(blade, 3 if i == 0 else 4))  # one blade differs: breaks the n-fold turn
    if rng.random() < 0.5:  # guard ring
        parts.append(Part(ring(blade_len * 1.1, 0.01, hub + [0.1, 0, 0], axis=(1, 0, 0)), 1))
    for part in parts[1:]:
        rotated(part.mesh, -tilt, [0, 1, 0], [0, 0, pole_h * 0.5])
    return parts


def random_part(rng: Rng, slot: int, lathe_p: float = 0.0) -> Part:
    """One primitive of random kind, size and orientation, centred at the origin."""
    kind = rng.integers(5)
    a, b, c = rng.uniform(0.08, 0.5, size=3)
    if lathe_p > 0 and rng.random() < lathe_p:
        mesh = lathe(rng, a * 0.6, b + 0.1)
    elif kind == 0:
        mesh = box([a, b, c * 0.6], [0, 0, 0])
    elif kind == 1:
        mesh = rod([0, 0, -a], [0, 0, a], b * 0.3)
    elif kind == 2:
        mesh = ball(a * 0.6, [0, 0, 0], scale=rng.uniform(0.5, 1.5, size=3))
    elif kind == 3:
        mesh = cone(a * 0.6, b + 0.1, [0, 0, -(b + 0.1) / 2])
    else:
        mesh = ring(a * 0.7, 0.02 + 0.05 * b, [0, 0, 0], arc=rng.uniform(np.pi, 2 * np.pi), facing=(1, 0, 0))
    axis = rng.normal(size=3)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * np.pi), axis / np.linalg.norm(axis)))
    return Part(mesh, slot)


def lathe(rng: Rng, radius: float, height: float) -> trimesh.Trimesh:
    """A surface of revolution about z: a random smooth profile (radius against height) revolved."""
    z = np.linspace(-height / 2, height / 2, 9)
    wave = rng.uniform(-0.5, 0.5, size=3)
    r = radius * (0.6 + 0.4 * np.abs(1 + sum(w * np.sin((k + 1) * np.pi * (z / height + 0.5))
                                             for k, w in enumerate(wave))))
    profile = np.column_stack([np.r_[0.0, r, 0.0], np.r_[z[0], z, z[-1]]])  # closed at both poles
    return trimesh.creation.revolve(profile, sections=SECTIONS)


def mirrored(part: Part, plane_x: float) -> Part:
    """The part reflected in the plane x = plane_x (faces reversed so that normals point out)."""
    vertices = part.mesh.vertices.copy()
    vertices[:, 0] = 2.0 * plane_x - vertices[:, 0]
    return Part(trimesh.Trimesh(vertices, part.mesh.faces[:, ::-1], process=False), part.colour_slot)


def build_assembly(rng: Rng, mirror_p: float = 0.0, lathe_p: float = 0.0) -> list[Part]:
    """An open-ended family: 3 to 7 random primitives, each attached at a surface point of an earlier one.

    Not a real category: training diversity of shape and part layout that no fixed family gives.
    ``lathe_p``: each part is, with this probability, a random surface of revolution instead.
    ``mirror_p``: with this probability the assembly is made mirror-symmetric (most made objects
    are): reflected in a plane through it, halves joined. Both at 0 draw nothing extra, so the
    assemblies stay as they were.
    """
    parts = [random_part(rng, 0, lathe_p)]
    for i in range(1, int(rng.integers(3, 8))):
        anchor = parts[int(rng.integers(len(parts)))].mesh
        point = anchor.vertices[int(rng.integers(len(anchor.vertices)))]
        part = random_part(rng, i, lathe_p)
        part.mesh.apply_translation(point - part.mesh.vertices[int(rng.integers(len(part.mesh.vertices)))])
        parts.append(part)
    if mirror_p > 0 and rng.random() < mirror_p:
        lo = min(p.mesh.bounds[0][0] for p in parts)
        hi = max(p.mesh.bounds[1][0] for p in parts)
        plane_x = lo + rng.uniform(0.2, 0.5) * (hi - lo)  # through the assembly: the halves overlap
        parts += [mirrored(p, plane_x) for p in parts]
    return parts


def blob(rng: Rng) -> trimesh.Trimesh:
    """A deformed sphere: radius modulated by a few random low-frequency waves (a pebble, a fruit, a rock);
    one in three coarse enough to show facets (the renderer splits normals at sharp edges)."""
    mesh = trimesh.creation.icosphere(subdivisions=int(rng.choice([1, 3, 3])), radius=0.5)
    directions = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)  # (V, 3)
    waves = rng.normal(size=(int(rng.integers(3, 7)), 3)) * rng.uniform(1.0, 3.0)  # frequencies (K, 3)
    phases, amplitudes = rng.uniform(0, 2 * np.pi, len(waves)), rng.uniform(0.03, 0.12, len(waves))
    radius = 1.0 + np.sin(directions @ waves.T + phases) @ amplitudes  # (V,)
    mesh.vertices = directions * (0.5 * radius)[:, None] * rng.uniform(0.5, 1.0, size=3)
    return mesh


def superquadric(rng: Rng, n: int = 24) -> trimesh.Trimesh:
    """A superellipsoid of random exponents and axes: from a rounded box to a cushion to a spindle."""
    e1, e2 = rng.uniform(0.2, 1.6, size=2)
    axes = rng.uniform(0.2, 0.5, size=3)
    eta, omega = np.meshgrid(np.linspace(-np.pi / 2, np.pi / 2, n), np.linspace(-np.pi, np.pi, 2 * n, endpoint=False),
                             indexing="ij")

    def power(x, e):
        return np.sign(x) * np.abs(x) ** e

    xyz = np.stack([axes[0] * power(np.cos(eta), e1) * power(np.cos(omega), e2),
                    axes[1] * power(np.cos(eta), e1) * power(np.sin(omega), e2),
                    axes[2] * power(np.sin(eta), e1)], axis=-1).reshape(-1, 3)
    return trimesh.convex.convex_hull(xyz)  # every superellipsoid with exponents <= 2 is convex


def build_blob(rng: Rng) -> list[Part]:
    """One smooth deformed body, sometimes with a second one fused on (a gourd, a stone, a bun)."""
    parts = [Part(blob(rng), 0)]
    if rng.random() < 0.4:
        second = blob(rng)
        second.apply_scale(rng.uniform(0.4, 0.8))
        second.apply_translation(_unit(rng.normal(size=3)) * 0.3)
        parts.append(Part(second, 1))
    return parts


def build_vessel(rng: Rng) -> list[Part]:
    """A surface of revolution (bottle, vase, jar, bowl) with optional handle, spout and lid."""
    height = rng.uniform(0.4, 1.2)
    radius = rng.uniform(0.15, 0.45)
    body = lathe(rng, radius, height)
    body.apply_translation([0, 0, height / 2])
    parts = [Part(body, 0)]
    if rng.random() < 0.45:  # a handle on one side
        size = rng.uniform(0.1, 0.25)
        parts.append(Part(ring(size, rng.uniform(0.02, 0.05), [radius * 0.9, 0, height * rng.uniform(0.35, 0.65)],
                               axis=(0, 1, 0), arc=np.pi * rng.uniform(0.9, 1.2), facing=(1, 0, 0)), 1))
    if rng.random() < 0.35:  # a spout opposite the handle
        z = height * rng.uniform(0.3, 0.7)
        parts.append(Part(rod([-radius * 0.8, 0, z], [-radius - rng.uniform(0.1, 0.35), 0, z + rng.uniform(0.05, 0.3)],
                              rng.uniform(0.02, 0.05)), 2))
    if rng.random() < 0.4:  # a lid or cap
        parts.append(Part(rod([0, 0, height * 0.98], [0, 0, height + rng.uniform(0.03, 0.12)],
                              radius * rng.uniform(0.3, 0.9)), 3))
    return parts


def build_solid(rng: Rng) -> list[Part]:
    """A superquadric body (rounded box, cushion, capsule), sometimes with a smaller one on top."""
    parts = [Part(superquadric(rng), 0)]
    if rng.random() < 0.5:
        top = superquadric(rng)
        top.apply_scale(rng.uniform(0.3, 0.6))
        top.apply_translation([rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), parts[0].mesh.bounds[1][2]])
        parts.append(Part(top, 1))
    return parts


CATEGORIES: dict[str, Callable[[Rng], list[Part]]] = {
    "airplane": build_airplane, "bench": build_bench, "car": build_car, "chair": build_chair,
    "desk_fan": build_desk_fan, "guitar": build_guitar, "hammer": build_hammer, "lamp": build_lamp,
    "mug": build_mug, "shelf": build_shelf, "table": build_table, "teapot": build_teapot,
}
# Families that are not object categories: built only when ``meshes.assemblies`` asks for them.
# Their counts: ``meshes.assemblies`` and ``meshes.shape_families``.
EXTRA_FAMILIES: dict[str, Callable[[Rng], list[Part]]] = {"assembly": build_assembly, "blob": build_blob,
                                                          "vessel": build_vessel, "solid": build_solid}


# --- appearance ----------------------------------------------------------------------------

def palette(rng: Rng, size: int = 6) -> np.ndarray:
    """``size`` distinct RGB colours in [0, 1]: hues spread by the golden ratio."""
    hue0 = rng.random()
    colours = []
    for i in range(size):
        hue = (hue0 + i * 0.618034) % 1.0
        colours.append(colorsys.hsv_to_rgb(hue, rng.uniform(0.45, 0.9), rng.uniform(0.55, 0.95)))
    return np.asarray(colours)


def vertex_colours(vertices: np.ndarray, base: np.ndarray, pattern: dict) -> np.ndarray:
    """RGBA uint8 per vertex: base colour x two gradients x stripes (all in object space)."""
    shade = 0.6 + 0.4 * (vertices @ pattern["shade_dir"] + 0.5)       # (V,) in [0.4, 1]
    tint = np.clip(vertices @ pattern["tint_dir"] + 0.5, 0, 1)[:, None]  # (V, 1)
    stripes = 0.85 + 0.15 * np.sign(np.sin(2 * np.pi * pattern["stripe_freq"] * (vertices @ pattern["stripe_dir"])))
    rgb = (base[None] * (1 - 0.35 * tint) + pattern["tint"][None] * 0.35 * tint) * (shade * stripes)[:, None]
    rgba = np.concatenate([np.clip(rgb, 0, 1) * 255, np.full((len(vertices), 1), 255.0)], axis=1)
    return np.round(rgba).astype(np.uint8)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


# Appearance modes of an object (``meshes.appearance`` gives each a weight):
# parts: each part its own palette colour, with the gradients and stripes (the original set);
# single: one palette colour for the whole object, gradients and stripes kept;
# plain: one flat material colour (white, grey, black, wood, metal, plastic), no pattern;
# two_tone: a body material and an accent material on the other parts, no pattern;
# textured: a material colour under a smooth 3D noise (grain, marbling), with a printed band half the time.
APPEARANCES = ("parts", "single", "plain", "two_tone", "textured")


def material_colour(rng: Rng) -> np.ndarray:
    """One RGB colour in [0, 1] as real materials come: a share white, grey, black, wood, metal, plastic."""
    kind = rng.choice(6, p=[0.2, 0.15, 0.12, 0.15, 0.13, 0.25])
    if kind == 0:  # white / off-white
        return np.clip(rng.uniform(0.82, 0.97) + rng.normal(0, 0.02, 3), 0, 1)
    if kind == 1:  # grey
        return np.full(3, rng.uniform(0.35, 0.75))
    if kind == 2:  # black / near-black
        return np.full(3, rng.uniform(0.05, 0.2))
    if kind == 3:  # wood / leather
        return np.asarray(colorsys.hsv_to_rgb(rng.uniform(0.05, 0.11), rng.uniform(0.35, 0.75), rng.uniform(0.3, 0.8)))
    if kind == 4:  # metal: cool greys, brass
        if rng.random() < 0.7:
            return np.clip(np.full(3, rng.uniform(0.5, 0.85)) + [0, 0, 0.03], 0, 1)
        return np.asarray(colorsys.hsv_to_rgb(rng.uniform(0.11, 0.15), rng.uniform(0.4, 0.7), rng.uniform(0.6, 0.9)))
    return np.asarray(colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.5, 0.95), rng.uniform(0.4, 0.95)))  # plastic


def smooth_noise(vertices: np.ndarray, rng_state: dict) -> np.ndarray:
    """(V,) in about [-1, 1]: a sum of random low-frequency 3D waves (object space)."""
    return np.sin(vertices @ rng_state["freqs"].T + rng_state["phases"]).mean(axis=1) * np.sqrt(2.0)


def textured_colours(vertices: np.ndarray, base: np.ndarray, texture: dict) -> np.ndarray:
    """RGB (V, 3): the base material under noise; inside the printed band a label colour with stripes."""
    rgb = base[None] * (1.0 + texture["strength"] * smooth_noise(vertices, texture))[:, None]
    if texture["band"] is not None:
        height = vertices @ texture["band"]["axis"]
        inside = np.abs(height - texture["band"]["centre"]) < texture["band"]["half_width"]
        print_ = np.sin(2 * np.pi * texture["band"]["freq"] * (vertices @ texture["band"]["print_dir"])) > 0
        label = np.where(print_[:, None], texture["band"]["ink"][None], texture["band"]["paper"][None])
        rgb = np.where(inside[:, None], label, rgb)
    return rgb


def appearance_draws(rng: Rng, weights: dict[str, float]) -> dict:
    """Everything an object's appearance needs, from its own generator (the shape's draws stay apart)."""
    names = [name for name in APPEARANCES if weights.get(name, 0.0) > 0]
    p = np.asarray([weights[name] for name in names], dtype=float)
    mode = names[int(rng.choice(len(names), p=p / p.sum()))]
    draws = {"mode": mode, "body": material_colour(rng), "accent": material_colour(rng),
             "accent_p": rng.uniform(0.3, 1.0)}
    band = None
    if rng.random() < 0.5:
        ink, paper = material_colour(rng), material_colour(rng)
        band = {"axis": _unit(rng.normal(size=3)), "centre": rng.uniform(-0.2, 0.2), "half_width": rng.uniform(0.06, 0.2),
                "print_dir": _unit(rng.normal(size=3)), "freq": rng.uniform(5, 15), "ink": ink, "paper": paper}
    draws["texture"] = {"freqs": rng.normal(size=(6, 3)) * rng.uniform(2.0, 8.0), "phases": rng.uniform(0, 2 * np.pi, 6),
                        "strength": rng.uniform(0.1, 0.35), "band": band}
    return draws


def draw_look(seed: int, object_id: str, appearance: dict[str, float] | None) -> dict | None:
    """The appearance an object draws from ``appearance``'s weights (:func:`appearance_draws`); None: parts,
    the original colouring, which draws nothing more."""
    if appearance and any(w > 0 for name, w in appearance.items() if name != "parts"):
        return appearance_draws(np.random.default_rng([seed, stable_int(object_id), 1]), appearance)
    return None


def appearance_for(category: str, weights: dict[str, float], appearance_categories: Sequence[str]) -> dict | None:
    """The appearance weights an object of ``category`` draws from (``meshes.appearance``); None: parts alone
    (the original colouring draws nothing more, so the set keeps its bytes), or a category outside
    ``meshes.appearance_categories`` when that names any."""
    if all(w == 0 for name, w in weights.items() if name != "parts"):
        return None
    if appearance_categories and category not in appearance_categories:
        return None
    return weights


def object_look(seed: int, object_id: str, category: str, weights: dict[str, float],
                appearance_categories: Sequence[str]) -> str:
    """The appearance mode (parts, single, plain, two_tone, textured) the generator draws for an object of
    the embedded set (``meshes.seed``, ``meshes.appearance``, ``meshes.appearance_categories``)."""
    look = draw_look(seed, object_id, appearance_for(category, weights, appearance_categories))
    return "parts" if look is None else look["mode"]


def to_rgba(rgb: np.ndarray) -> np.ndarray:
    rgba = np.concatenate([np.clip(rgb, 0, 1) * 255, np.full((len(rgb), 1), 255.0)], axis=1)
    return np.round(rgba).astype(np.uint8)


def part_colours(vertices: np.ndarray, slot: int, colours: np.ndarray, pattern: dict, look: dict | None,
                 accent_parts: set[int]) -> np.ndarray:
    """RGBA uint8 per vertex of one part under the object's appearance ``look`` (None: parts)."""
    mode = "parts" if look is None else look["mode"]
    if mode == "parts":
        return vertex_colours(vertices, colours[slot % len(colours)], pattern)
    if mode == "single":
        return vertex_colours(vertices, colours[0], pattern)
    base = look["accent"] if (mode == "two_tone" and slot in accent_parts) else look["body"]
    if mode == "textured":
        return to_rgba(textured_colours(vertices, base, look["texture"]))
    return to_rgba(np.broadcast_to(base, (len(vertices), 3)))


def make_object(category: str, seed: int, object_id: str, assembly_mirror_p: float = 0.0,
                assembly_lathe_p: float = 0.0, appearance: dict[str, float] | None = None) -> trimesh.Trimesh:
    """Build, normalise (bbox centre at the origin, longest side 1) and colour one object.

    ``appearance``: weights of the :data:`APPEARANCES` modes (None: parts alone). The mode and its
    colours come from a generator of their own, so an object keeps its shape under any appearance.
    """
    rng = object_rng(seed, object_id)
    if category == "assembly":
        parts = build_assembly(rng, assembly_mirror_p, assembly_lathe_p)
    else:
        parts = {**CATEGORIES, **EXTRA_FAMILIES}[category](rng)
    lo = np.min([p.mesh.bounds[0] for p in parts], axis=0)
    hi = np.max([p.mesh.bounds[1] for p in parts], axis=0)
    centre, scale = (lo + hi) / 2, 1.0 / float(np.max(hi - lo))
    colours = palette(rng)
    shade_dir = _unit(rng.normal(size=3))
    tint_dir = _unit(np.cross(shade_dir, _unit(rng.normal(size=3))))  # never parallel to shade_dir
    pattern = {"shade_dir": shade_dir, "tint_dir": tint_dir, "tint": np.asarray(colorsys.hsv_to_rgb(rng.random(), 0.8, 1.0)),
               "stripe_dir": _unit(rng.normal(size=3)), "stripe_freq": rng.uniform(4, 8)}
    look = draw_look(seed, object_id, appearance)
    slots = sorted({p.colour_slot for p in parts})
    accent_parts = set() if look is None else {s for s in slots[1:] if
                                               stable_int(f"{object_id}/{s}") % 1000 < 1000 * look["accent_p"]}
    meshes = []
    for part in parts:
        vertices = (part.mesh.vertices - centre) * scale
        vertices, faces = trimesh.remesh.subdivide_to_size(vertices, part.mesh.faces, max_edge=MAX_EDGE)
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=part_colours(
            vertices, part.colour_slot, colours, pattern, look, accent_parts))
        meshes.append(mesh)
    return trimesh.util.concatenate(meshes)
