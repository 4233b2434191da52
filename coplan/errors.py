"""Exception and warning types raised by coplan.

Every error names what was expected and what was received, and where the input came
from (file, row, field) when it came from a file. Catch ``CoplanError`` to catch them all.
Warnings of a documented fallback (the library went on with a substitute, and says which)
are ``CoplanWarning`` subclasses, so that a caller can filter them or turn them into errors
(``warnings.simplefilter("error", CoplanWarning)``).
"""
from __future__ import annotations

from pathlib import Path


class CoplanError(Exception):
    """Base class of every error coplan raises on purpose."""


class ConfigError(CoplanError, ValueError):
    """A configuration value is out of range or inconsistent."""


class ShapeError(CoplanError, ValueError):
    """An array has the wrong shape, dtype or non-finite values (raised by ``validate()``)."""


class DataFormatError(CoplanError, ValueError):
    """A data file does not follow the V2X-Seq TFD format.

    Attributes:
        path: the offending file, or None when the data did not come from a file.
        row: 1-based line number in the file (the header is line 1), or None.
        field: the column or JSON key at fault, or None.
    """

    def __init__(self, message: str, *, path: str | Path | None = None,
                 row: int | None = None, field: str | None = None):
        self.path = None if path is None else Path(path)
        self.row = row
        self.field = field
        where = []
        if path is not None:
            where.append(str(path))
        if row is not None:
            where.append(f"line {row}")
        if field is not None:
            where.append(f"field {field!r}")
        prefix = ", ".join(where)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class LayoutError(CoplanError, FileNotFoundError):
    """A dataset folder does not have the V2X-Seq TFD layout (or the split asked for is absent)."""


class MapError(DataFormatError):
    """An HD-map JSON file is malformed (bad point strings, lanes with < 2 points, missing keys)."""


class CorruptSceneError(DataFormatError):
    """A scene whose content cannot give valid samples (no AV, no TARGET_AGENT).

    ``reason`` is a short machine-readable code (``"no_av"``, ``"no_target_agent"``,
    ``"several_target_agents"``); preprocessing counts these scenes and goes on, where a format
    error stops it.
    """

    def __init__(self, message: str, *, scene_id: str, reason: str, path: str | Path | None = None,
                 field: str | None = None, row: int | None = None):
        self.scene_id = scene_id
        self.reason = reason
        super().__init__(message, path=path, row=row, field=field)


class CacheError(CoplanError):
    """A preprocessing cache entry cannot be trusted.

    ``kind`` is ``"stale"`` (config, sources or code changed), ``"partial"`` (truncated or
    checksum mismatch) or ``"foreign"`` (not a coplan entry / unreadable).
    """

    def __init__(self, message: str, *, kind: str):
        self.kind = kind
        super().__init__(message)

    def __reduce__(self):  # picklable across worker processes despite the keyword-only ``kind``
        import functools

        return functools.partial(type(self), kind=self.kind), self.args


class RouteError(CoplanError, ValueError):
    """The ego has no route: it is off the map, no lane fits its heading, or the goal is unreachable."""


class SolverError(CoplanError):
    """A solver failed where there is no fallback to hide it behind.

    The refiners never raise it: a failed solve keeps the candidate and says why in
    ``SolverInfo.fallback_reason``. ``planners.differentiable.build_cvxpylayer`` (a reference
    for checks, with no candidate to keep) raises it when its solve fails or returns a point
    that violates the QP's constraints.
    """


class CoplanWarning(UserWarning):
    """Base class of the warnings coplan issues when it falls back to a documented substitute."""


class RouteWarning(CoplanWarning):
    """The route went on with a substitute: e.g. a goal off the lane graph was projected onto the
    nearest lane point the ego can reach (``coplan.route.ego_route``)."""


class DimensionWarning(CoplanWarning):
    """A track's box size is implausible for its agent type (e.g. a car 1.8 m long and 4.5 m wide).

    ``TFDDataset.load`` swaps length and width where that is unambiguous and says so; the message
    names the file, the track id and the values (``coplan.data.tfd.repair_swapped_sizes``)."""
