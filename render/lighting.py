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
    """``direction`` (3,) is the unit vector the light travels along (from the light to the object)."""

    direction: np.ndarray
    intensity: float
    ambient: float

    @property
    def azimuth_rad(self) -> float:
        """Azimuth (about world +z) of the direction the light comes *from*."""
        return float(np.arctan2(-self.direction[1], -self.direction[0]))


DEFAULT_LIGHTING = Lighting(direction=np.array([-0.3, -0.4, -0.866]) / np.linalg.norm([-0.3, -0.4, -0.866]),
                            intensity=3.0, ambient=0.4)


def sample_lighting(rng: np.random.Generator, intensity_range: tuple[float, float] = (2.0, 4.0),
                    elevation_range_deg: tuple[float, float] = (10.0, 90.0),
                    ambient_range: tuple[float, float] = (0.3, 0.6)) -> Lighting:
    """One object's light: the source direction uniform on the zone above the given elevations."""
    source = sample_directions(rng, 1, elevation_range_deg)[0]  # where the light comes from
    intensity = float(rng.uniform(*intensity_range))
    ambient = float(rng.uniform(*ambient_range))
    return Lighting(direction=-source, intensity=intensity, ambient=ambient)
