"""Ground truth of a simulated run: what really happened, kept apart from what the sensors saw.

The traffic simulation (``coplan.sim.traffic``) records a ``GroundTruth``; the sensor
models (``coplan.sim.sensors``) turn it into vehicle-view and infrastructure-view
detections; the V2X link (``coplan.data.v2x``) degrades what the infrastructure shares.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coplan.errors import ShapeError
from coplan.types import AgentTracks, Tag


@dataclass(frozen=True, kw_only=True)
class GroundTruth(AgentTracks):
    """True states of every road user of a run on a regular grid of step ``dt``, global frame.

    An ``AgentTracks`` (its fields, properties and validation) whose mask says who is in the
    simulation, plus what only the simulator knows:

        present     [A,T] bool in the simulation at that frame; ``valid`` is the same array
        tags        [A] int8 derived: ``Tag.AV`` for the ego, ``Tag.OTHERS`` for everyone else
                    (dataset tags are the scene cutter's, ``coplan.sim.traffic.SceneCut.tags``)
        ego_id      str | None the simulated AV (the ego), when there is one
        routes      dict id -> tuple of SUMO edge ids the agent drives/walks (its intention)
        collisions  list of (frame, id, id) collisions SUMO reported
        dt          [s] frame period

    ``ids`` are simulator ids (SUMO vehicle / person ids); states are zero where absent.
    """

    tags: np.ndarray = field(init=False, repr=False)
    valid: np.ndarray = field(init=False, repr=False)
    present: np.ndarray
    ego_id: str | None = None
    routes: dict[str, tuple[str, ...]] = field(default_factory=dict)
    collisions: list[tuple[int, str, str]] = field(default_factory=list)
    dt: float = 0.1

    def __post_init__(self):
        object.__setattr__(self, "valid", self.present)
        tags = np.full(self.ids.shape[0], int(Tag.OTHERS), dtype=np.int8)
        tags[self.ids == self.ego_id] = int(Tag.AV)
        object.__setattr__(self, "tags", tags)

    @classmethod
    def from_tracks(cls, tracks: AgentTracks, *, dt: float, ego_id: str | None = None) -> "GroundTruth":
        """The ground truth whose road users are ``tracks`` (``valid`` read as present), on a grid of step ``dt``."""
        return cls(ids=tracks.ids, types=tracks.types, sub_types=tracks.sub_types, sizes=tracks.sizes,
                   states=tracks.states, z=tracks.z, timestamps=tracks.timestamps, present=tracks.valid,
                   ego_id=ego_id, dt=dt)

    @property
    def ego_index(self) -> int | None:
        if self.ego_id is None:
            return None
        hits = np.flatnonzero(self.ids == self.ego_id)
        return int(hits[0]) if hits.size else None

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
        """``AgentTracks.validate``, and the frames a regular grid of step ``dt``."""
        super().validate(where)
        t = self.num_frames
        if t > 1 and not np.allclose(np.diff(self.timestamps), self.dt):
            raise ShapeError(f"{where}: timestamps must be a regular grid of step dt={self.dt}")
        return self
