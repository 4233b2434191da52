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
class SampleConfig:
    """Everything that decides what a preprocessed sample contains (hashed into the cache key)."""

    time: TimeConfig = field(default_factory=TimeConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    map: MapConfig = field(default_factory=MapConfig)
    corrupt_av_distance: float = 200.0  # [m] AV farther than this from every agent -> corrupt scene

    def fingerprint(self) -> str:
        """Stable 16-hex-digit hash of every field (used in cache keys)."""
        blob = json.dumps(dataclasses.asdict(self), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]
