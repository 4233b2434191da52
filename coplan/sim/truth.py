"""Ground truth of a simulated run: what really happened, kept apart from what the sensors saw.

The traffic simulation (``coplan.sim.traffic``) records a ``GroundTruth``; the sensor
models (``coplan.sim.sensors``) turn it into vehicle-view and infrastructure-view
detections; the V2X link (``coplan.sim.v2x``) degrades what the infrastructure shares.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coplan.errors import ShapeError
from coplan.types import AgentState, AgentType, SubType


@dataclass(frozen=True)
class GroundTruth:
    """True states of every road user of a run on a regular 10 Hz grid, global frame.

    Fields:
        ids         [A] str    simulator ids (SUMO vehicle / person ids), unique
        types       [A] int8   ``AgentType``
        sub_types   [A] int8   ``SubType``
        sizes       [A,3]      length, width, height [m]
        timestamps  [T] float64 [s] Unix-like time of each frame (step ``dt``)
        states      [A,T,5]    ``AgentState`` columns (x, y [m], heading [rad], vx, vy [m/s]); zero where absent
        z           [A,T]      box-centre height [m]
        present     [A,T] bool in the simulation at that frame
        ego_id      str | None the simulated AV (the ego), when there is one
        routes      dict id -> tuple of SUMO edge ids the agent drives/walks (its intention)
        collisions  list of (frame, id, id) collisions SUMO reported
        dt          [s] frame period
    """

    ids: np.ndarray
    types: np.ndarray
    sub_types: np.ndarray
    sizes: np.ndarray
    timestamps: np.ndarray
    states: np.ndarray
    z: np.ndarray
    present: np.ndarray
    ego_id: str | None = None
    routes: dict[str, tuple[str, ...]] = field(default_factory=dict)
    collisions: list[tuple[int, str, str]] = field(default_factory=list)
    dt: float = 0.1

    @property
    def num_agents(self) -> int:
        return int(self.ids.shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def ego_index(self) -> int | None:
        if self.ego_id is None:
            return None
        hits = np.flatnonzero(self.ids == self.ego_id)
        return int(hits[0]) if hits.size else None

    @property
    def xy(self) -> np.ndarray:
        return self.states[..., AgentState.X:AgentState.Y + 1]

    def window(self, start: int, stop: int) -> "GroundTruth":
        """Frames ``start .. stop-1`` (agents never present in them are dropped)."""
        present = self.present[:, start:stop]
        keep = present.any(axis=1)
        kept_ids = set(self.ids[keep].tolist())
        return GroundTruth(
            ids=self.ids[keep], types=self.types[keep], sub_types=self.sub_types[keep], sizes=self.sizes[keep],
            timestamps=self.timestamps[start:stop], states=self.states[keep, start:stop], z=self.z[keep, start:stop],
            present=present[keep], ego_id=self.ego_id if self.ego_id in kept_ids else None,
            routes={k: v for k, v in self.routes.items() if k in kept_ids},
            collisions=[(f - start, a, b) for f, a, b in self.collisions if start <= f < stop], dt=self.dt)

    def validate(self, where: str = "GroundTruth") -> "GroundTruth":
        a, t = self.ids.shape[0], self.timestamps.shape[0]
        expect = {"types": (a,), "sub_types": (a,), "sizes": (a, 3), "states": (a, t, 5), "z": (a, t),
                  "present": (a, t)}
        for name, shape in expect.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ShapeError(f"{where}: {name} must have shape {shape}, got {got}")
        if not np.isfinite(self.states).all() or not np.isfinite(self.sizes).all():
            raise ShapeError(f"{where}: states and sizes must be finite")
        if len(set(self.ids.tolist())) != a:
            raise ShapeError(f"{where}: ids must be unique")
        if not set(np.unique(self.types).tolist()) <= {int(e) for e in AgentType}:
            raise ShapeError(f"{where}: types outside AgentType")
        if not set(np.unique(self.sub_types).tolist()) <= {int(e) for e in SubType}:
            raise ShapeError(f"{where}: sub_types outside SubType")
        if t > 1 and not np.allclose(np.diff(self.timestamps), self.dt):
            raise ShapeError(f"{where}: timestamps must be a regular grid of step dt={self.dt}")
        return self
