"""Configuration objects: every time base, radius and threshold lives here, once.

All values are SI (metres, seconds, radians). Configs are frozen dataclasses; derive a
variant with ``dataclasses.replace``. ``fingerprint()`` gives the stable hash used to
key the preprocessing cache.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field

from coplan.errors import ConfigError
from coplan.types import AgentType, SubType


@dataclass(frozen=True)
class TimeConfig:
    """Time base of the raw data and of the model.

    The raw V2X-Seq data is 10 Hz; the model works at 5 Hz. A sample at current raw
    frame ``t`` uses raw frames ``t - stride*(history_steps-1) .. t`` (step ``stride``)
    as history and ``t + stride .. t + stride*future_steps`` as future.
    """

    raw_dt: float = 0.1  # [s] raw frame period (10 Hz)
    dt: float = 0.2  # [s] model step (5 Hz)
    history_steps: int = 16  # 3 s plus the current step
    future_steps: int = 25  # 5 s
    first_current_frame: int = 30  # [raw frame] first sample's current frame
    last_current_frame: int = 49  # [raw frame] last sample's current frame (inclusive)
    observed_frames: int = 50  # [raw frames] observed part of a fragment (fusion runs on it)

    def __post_init__(self):
        if self.raw_dt <= 0 or self.dt <= 0:
            raise ConfigError(f"time steps must be positive, got raw_dt={self.raw_dt}, dt={self.dt}")
        ratio = self.dt / self.raw_dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ConfigError(f"dt={self.dt} must be a whole multiple of raw_dt={self.raw_dt}")
        if self.history_steps < 1 or self.future_steps < 1:
            raise ConfigError(f"history_steps and future_steps must be >= 1, got "
                              f"{self.history_steps}, {self.future_steps}")
        if self.first_current_frame < self.stride * (self.history_steps - 1):
            raise ConfigError(f"first_current_frame={self.first_current_frame} leaves less than "
                              f"{self.history_s} s of history")
        if self.last_current_frame < self.first_current_frame:
            raise ConfigError("last_current_frame must be >= first_current_frame")

    @property
    def stride(self) -> int:
        """Raw frames per model step."""
        return int(round(self.dt / self.raw_dt))

    @property
    def history_s(self) -> float:
        return self.dt * (self.history_steps - 1)

    @property
    def future_s(self) -> float:
        return self.dt * self.future_steps

    @property
    def current_frames(self) -> range:
        return range(self.first_current_frame, self.last_current_frame + 1)


@dataclass(frozen=True)
class FusionConfig:
    """The devkit's PP-VIC stitching rule (see shared/docs/v2x-seq-tfd.md)."""

    iou_threshold: float = 0.3  # minimum axis-aligned BEV IoU of a matched pair
    min_matched_frames: int = 3  # weaker associations are rejected
    min_matched_fraction: float = 0.25  # of the shorter track's observed length
    ego_radius: float = 6.0  # [m] infrastructure track nearest the AV within this is the AV itself

    def __post_init__(self):
        if not 0.0 < self.iou_threshold <= 1.0:
            raise ConfigError(f"iou_threshold must be in (0, 1], got {self.iou_threshold}")
        if self.min_matched_frames < 1 or not 0.0 <= self.min_matched_fraction <= 1.0:
            raise ConfigError("min_matched_frames must be >= 1 and min_matched_fraction in [0, 1]")
        if self.ego_radius < 0:
            raise ConfigError(f"ego_radius must be >= 0, got {self.ego_radius}")


@dataclass(frozen=True)
class MapConfig:
    """How the HD map is cropped and cut into model elements."""

    crop_radius: float = 250.0  # [m] around the AV's current position
    segment_points: int = 21  # points per lane segment / polygon
    segment_length: float = 20.0  # [m] lanes longer than this are cut into pieces

    def __post_init__(self):
        if self.crop_radius <= 0 or self.segment_length <= 0:
            raise ConfigError("crop_radius and segment_length must be positive")
        if self.segment_points < 2:
            raise ConfigError(f"segment_points must be >= 2, got {self.segment_points}")


@dataclass(frozen=True)
class JumpConfig:
    """When a track's position jumps: a step farther than ``max_speed * gap + jitter``.

    Real V2X-Seq tracks jump 7-14 m in 0.1 s at times (a tracker's identity switch or a
    bad detection: the source, not a copying error). The sample builder keeps the largest
    plausible part of each such track and marks the rest invalid (``coplan.data.samples``,
    "Jumps"); the counts are reported, never hidden.
    """

    enabled: bool = True
    max_speed_vehicle: float = 40.0  # [m/s]
    max_speed_bicycle: float = 20.0  # [m/s] (motorcyclists are BICYCLE in TFD)
    max_speed_pedestrian: float = 8.0  # [m/s]
    jitter: float = 0.5  # [m] position noise allowed on top, per step

    def __post_init__(self):
        for name in ("max_speed_vehicle", "max_speed_bicycle", "max_speed_pedestrian"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0 m/s, got {getattr(self, name)!r}")
        if not self.jitter >= 0:
            raise ConfigError(f"jitter must be >= 0 m, got {self.jitter!r}")

    def max_speed(self, agent_type: int) -> float:
        """[m/s] the limit of one ``AgentType`` code."""
        return {AgentType.VEHICLE: self.max_speed_vehicle, AgentType.BICYCLE: self.max_speed_bicycle,
                AgentType.PEDESTRIAN: self.max_speed_pedestrian}[AgentType(agent_type)]


@dataclass(frozen=True)
class ReaderConfig:
    """What the TFD reader puts in the fields that the V2X-Seq release leaves empty.

    The released vehicle and cooperative files leave ``type``/``sub_type`` and the box size
    of the AV's rows (tag AV) empty; the reader fills them with these values, with one
    warning per file (``coplan.data.tfd``, "Empty fields"). The defaults are the
    simulator's AV (``coplan.sim.traffic.EgoSpec``): a car of 4.6 x 1.85 x 1.5 m.
    """

    av_type: str = "VEHICLE"  # AgentType name
    av_sub_type: str = "CAR"  # SubType name
    av_length: float = 4.6  # [m]
    av_width: float = 1.85  # [m]
    av_height: float = 1.5  # [m]

    def __post_init__(self):
        if self.av_type not in AgentType.__members__:
            raise ConfigError(f"av_type must be one of {', '.join(AgentType.__members__)}, got {self.av_type!r}")
        if self.av_sub_type not in SubType.__members__:
            raise ConfigError(f"av_sub_type must be one of {', '.join(SubType.__members__)}, "
                              f"got {self.av_sub_type!r}")
        for name in ("av_length", "av_width", "av_height"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 < value < 30.0):
                raise ConfigError(f"{name} must be a size in (0, 30) m, got {value!r}")


@dataclass(frozen=True)
class SampleConfig:
    """Everything that decides what a preprocessed sample contains (hashed into the cache key)."""

    reader: ReaderConfig = field(default_factory=ReaderConfig)
    time: TimeConfig = field(default_factory=TimeConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    jumps: JumpConfig = field(default_factory=JumpConfig)
    map: MapConfig = field(default_factory=MapConfig)
    corrupt_av_distance: float = 200.0  # [m] AV farther than this from every agent -> corrupt scene

    def fingerprint(self) -> str:
        """Stable 16-hex-digit hash of every field (used in cache keys)."""
        return fingerprint(self)


def fingerprint(config) -> str:
    """Stable 16-hex-digit hash of every field of a config dataclass (nested ones included)."""
    blob = json.dumps(dataclasses.asdict(config), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
