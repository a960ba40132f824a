"""Per-object lighting: one directional key light fixed in the world, plus ambient.

The protocol randomises one light per object (not per view), so the object's shading
is consistent across its views, as for a real object in a room. The ambient term keeps
the side facing away from the light visible. Each backend maps this spec to what it has:

- pyrender: a ``DirectionalLight`` of ``intensity`` and scene ambient ``ambient``;
- Blender Cycles: a sun lamp of strength ``intensity`` and a uniform grey world of
  strength ``ambient``;
- Blender Workbench: it ignores scene lights; its studio light is turned to the light's
  azimuth (world-space lighting), so views of one object stay consistently lit.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from render.camera import sample_directions


@dataclass(frozen=True)
class Lighting:
    """How one object is lit and how its surface answers the light.

    ``direction`` (3,) is the unit vector the key light travels along (from the light to the object);
    ``fills`` are further directional lights as (direction, intensity); ``roughness`` and ``metallic``
    are the surface's PBR response (pyrender; Blender keeps its own materials).
    """

    direction: np.ndarray
    intensity: float
    ambient: float
    fills: tuple[tuple[np.ndarray, float], ...] = ()
    roughness: float = 0.8
    metallic: float = 0.0

    @property
    def azimuth_rad(self) -> float:
        """Azimuth (about world +z) of the direction the light comes *from*."""
        return float(np.arctan2(-self.direction[1], -self.direction[0]))


DEFAULT_LIGHTING = Lighting(direction=np.array([-0.3, -0.4, -0.866]) / np.linalg.norm([-0.3, -0.4, -0.866]),
                            intensity=3.0, ambient=0.4)


def sample_lighting(rng: np.random.Generator, intensity_range: tuple[float, float] = (2.0, 4.0),
                    elevation_range_deg: tuple[float, float] = (10.0, 90.0),
                    ambient_range: tuple[float, float] = (0.3, 0.6), fill_lights: int = 0,
                   gloss_p: float = 0.0, look_rng: np.random.Generator | None = None) -> Lighting:
    """One object's light: the source direction uniform on the zone above the given elevations.

    ``fill_lights`` and ``gloss_p`` draw from ``look_rng`` only (when either is set), so the key
    light of an object stays what it was without them.
    """
    source = sample_directions(rng, 1, elevation_range_deg)[0]  # where the light comes from
    intensity = float(rng.uniform(*intensity_range))
    ambient = float(rng.uniform(*ambient_range))
    if look_rng is None or (fill_lights == 0 and gloss_p == 0):
        return Lighting(direction=-source, intensity=intensity, ambient=ambient)
    count = int(look_rng.integers(0, fill_lights + 1))
    fills = tuple((-d, float(intensity * look_rng.uniform(0.2, 0.6)))
                  for d in sample_directions(look_rng, count, None)) if count else ()
    roughness, metallic = 0.8, 0.0
    if look_rng.random() < gloss_p:
        roughness = float(look_rng.uniform(0.15, 0.5))
        metallic = float(look_rng.uniform(0.5, 0.9)) if look_rng.random() < 0.5 else 0.0
    ambient *= 1.0 - 0.3 * (count > 0)  # fills brighten the shadows that ambient would
    return Lighting(direction=-source, intensity=intensity, ambient=float(ambient), fills=fills,
                    roughness=roughness, metallic=metallic)
