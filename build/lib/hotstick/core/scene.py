"""A scenario's geometry as arrays: the hazards every clearance computation runs against.

Conductors are capsules as given. Cylinders become capsules of the same axis and radius, boxes the
capsule that encloses them (`core.geometry.box_enclosing_capsule`): both contain the true shape, so
a distance kept from them is kept from the obstacle. The ground is the plane z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hotstick.core.geometry import box_enclosing_capsule
from hotstick.core.scenario import Scenario


@dataclass(frozen=True)
class SceneGeometry:
    """Hazard capsules of one scene. Conductors first, then obstacles, in scenario order."""

    conductor_names: tuple[str, ...]
    conductor_segments_m: np.ndarray  # (C, 2, 3)
    conductor_radii_m: np.ndarray  # (C,)
    obstacle_names: tuple[str, ...]
    obstacle_segments_m: np.ndarray  # (O, 2, 3)
    obstacle_radii_m: np.ndarray  # (O,)
    clearance_m: float
    """Minimum approach distance of the conductive arm to every conductor."""

    @property
    def n_conductors(self) -> int:
        return len(self.conductor_names)

    @property
    def hazard_segments_m(self) -> np.ndarray:
        """Conductors then obstacles, (C + O, 2, 3)."""
        return np.concatenate([self.conductor_segments_m, self.obstacle_segments_m])

    @property
    def hazard_radii_m(self) -> np.ndarray:
        return np.concatenate([self.conductor_radii_m, self.obstacle_radii_m])

    def conductor_index(self, name: str | None) -> int:
        """Index of a conductor by name, -1 for None."""
        return -1 if name is None else self.conductor_names.index(name)

    def shifted(self, conductor_offsets_m: np.ndarray) -> SceneGeometry:
        """The same scene with each conductor translated by its offset (C, 3)."""
        return SceneGeometry(
            self.conductor_names,
            self.conductor_segments_m + np.asarray(conductor_offsets_m)[:, None, :],
            self.conductor_radii_m,
            self.obstacle_names,
            self.obstacle_segments_m,
            self.obstacle_radii_m,
            self.clearance_m,
        )

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> SceneGeometry:
        c_seg = np.zeros((0, 2, 3))
        c_rad = np.zeros(0)
        if scenario.conductors:
            c_seg = np.stack([np.stack([c.p0, c.p1]) for c in scenario.conductors])
            c_rad = np.array([c.radius_m for c in scenario.conductors])
        o_seg, o_rad = [], []
        for o in scenario.obstacles:
            if o.shape == "box":
                seg, rad = box_enclosing_capsule(o.center, o.half_extents_m, o.yaw_rad)
            else:
                seg, rad = np.stack([o.p0, o.p1]), float(o.radius_m)
            o_seg.append(seg)
            o_rad.append(rad)
        return cls(
            tuple(c.name for c in scenario.conductors),
            c_seg,
            c_rad,
            tuple(o.name for o in scenario.obstacles),
            np.stack(o_seg) if o_seg else np.zeros((0, 2, 3)),
            np.array(o_rad),
            float(scenario.clearance_m),
        )
