"""What the ego's sensor sees, for the safety layer's occluded conflict zones (``planners.safety.Sight``).

``planners`` does not import ``coplan.sim`` (the layers of shared/DESIGN.md), so the planning face
builds the sight test from the simulator's sensor model and passes it to ``planners.safety``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coplan.sim.sensors import VehicleSensorConfig, visible_fraction

__all__ = ["VehicleSight"]


@dataclass(frozen=True)
class VehicleSight:
    """``planners.safety.Sight`` of the ego's vehicle sensor: a target box is seen when its centre is
    within ``sensor.max_range`` of the sensor and at least ``sensor.min_visible_fraction`` of its
    outline samples (at ``target_height_fraction`` of its height) are visible past the occluders
    from ``mount_height`` (``coplan.sim.sensors.visible_fraction``, the 2.5-D test the simulator's
    vehicle view uses)."""

    sensor: VehicleSensorConfig = field(default_factory=VehicleSensorConfig)

    def __call__(self, observer_xy: np.ndarray, target_corners: np.ndarray, target_heights: np.ndarray,
                 occluders: np.ndarray, occluder_heights: np.ndarray) -> np.ndarray:
        """[N] bool seen, for targets [N,4,2] of heights [N] [m] past occluders [M,4,2] of heights [M] [m]."""
        sensor = self.sensor
        centre = np.asarray(target_corners, dtype=np.float64).mean(axis=1)
        seen = np.hypot(centre[:, 0] - observer_xy[0], centre[:, 1] - observer_xy[1]) <= sensor.max_range
        if len(occluders) and seen.any():
            frac = visible_fraction(observer_xy, target_corners[seen], occluders,
                                    occluder_owner=np.full(len(occluders), -1), observer_height=sensor.mount_height,
                                    target_heights=sensor.target_height_fraction * np.asarray(target_heights)[seen],
                                    occluder_heights=occluder_heights, samples_per_edge=sensor.samples_per_edge)
            seen[seen] = frac >= sensor.min_visible_fraction
        return seen
