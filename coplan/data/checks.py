"""Small argument checks shared by the data layer and the simulator (which imports them from here).

Each raises ``ConfigError`` naming the argument (``check_rng``: ``TypeError``, the argument
is not a generator at all). ``wrap_exact`` is the heading wrap the sensor and link models
use, so that headings already wrapped pass through bit-identical.
"""
from __future__ import annotations

import math

import numpy as np

from coplan.errors import ConfigError
from coplan.geometry import wrap_angle

__all__ = ["is_finite_number", "check_instance", "check_number", "check_time", "check_seed", "check_rng", "wrap_exact"]


def is_finite_number(x) -> bool:
    """True for a finite Python int or float (not a bool)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def check_instance(name: str, value, cls: type, error: type[Exception] = ConfigError):
    """``value`` itself; ``error`` naming ``name`` unless it is a ``cls``."""
    if not isinstance(value, cls):
        article = "an" if cls.__name__[:1].lower() in "aeiou" else "a"
        raise error(f"{name}: expected {article} {cls.__name__}, got {type(value).__name__}")
    return value


def check_number(cls: str, name: str, value, lo: float, hi: float, *, lo_open: bool = False,
                 hi_open: bool = False, integer: bool = False) -> None:
    """ConfigError naming ``cls.name`` unless ``value`` is a number (an integer with ``integer``) in
    the interval from ``lo`` to ``hi`` (open at an end with ``lo_open`` / ``hi_open``)."""
    ok_type = isinstance(value, (int, np.integer)) if integer else isinstance(value, (int, float, np.number))
    if isinstance(value, bool) or not ok_type:
        kind = "an integer" if integer else "a number"
        raise ConfigError(f"{cls}.{name} must be {kind}, got {value!r}")
    v = float(value)
    if math.isnan(v) or (v <= lo if lo_open else v < lo) or (v >= hi if hi_open else v > hi):
        lb, rb = ("(" if lo_open else "["), (")" if hi_open else "]")
        raise ConfigError(f"{cls}.{name} must be in {lb}{lo}, {hi}{rb}, got {value!r}")


def check_time(name: str, v, allow_zero: bool) -> float:
    """``v`` as a float [s]: a finite time > 0 (>= 0 with ``allow_zero``)."""
    if not is_finite_number(v) or v < 0 or (v == 0 and not allow_zero):
        raise ConfigError(f"{name}: expected a {'non-negative' if allow_zero else 'positive'} time in s, got {v!r}")
    return float(v)


def check_seed(seed) -> int:
    """``seed`` as an int: an integer >= 0."""
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"seed: expected an int >= 0, got {seed!r}")
    return int(seed)


def check_rng(rng) -> np.random.Generator:
    """``rng`` itself; TypeError unless it is a ``numpy.random.Generator``."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator (np.random.default_rng(seed)), "
                        f"got {type(rng).__name__}")
    return rng


def wrap_exact(a) -> np.ndarray:
    """``wrap_angle`` applied only where needed: angles [rad] already in (-pi, pi] come back bit-identical."""
    a = np.asarray(a, dtype=np.float64)
    return np.where((a > -np.pi) & (a <= np.pi), a, wrap_angle(a))
