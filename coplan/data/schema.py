"""The V2X-Seq TFD file schema, and how its columns look once read.

A *trajectory table* is the ``pandas.DataFrame`` that ``coplan.data.tfd.read_trajectory_csv``
returns: one row per object per frame, in file order, with the columns of
``TRAJECTORY_COLUMNS`` (plus ``COOPERATIVE_EXTRA_COLUMNS`` for the cooperative view) and
one extra column ``line`` (the 1-based line of the row in its file, header = line 1; -1
for rows that did not come from a file). Column dtypes:

    city, id, intersect_id          str  (``object`` dtype)
    timestamp                       float64 [s] Unix time
    type, sub_type, tag             int8 codes of AgentType, SubType, Tag
    x, y, z, length, width, height  float64 [m]
    theta                           float64 [rad], as written (not re-wrapped)
    v_x, v_y                        float64 [m/s]
    vic_tag, from_side, car_side_id, road_side_id   str (cooperative view only; '' when empty)
    line                            int64

A *traffic-light table* has ``TRAFFIC_LIGHT_COLUMNS`` + ``line``: city, direction, lane_id,
intersect_id as str; timestamp, x, y float64; color_i int8 ``LightColor`` codes (UNKNOWN
for an empty cell); remain_i float64 [s] (NaN for an empty cell).
"""
from __future__ import annotations

from coplan.types import AgentType, LaneType, LightColor, SubType, Tag, TurnDirection

TRAJECTORY_COLUMNS: tuple[str, ...] = (
    "city", "timestamp", "id", "type", "sub_type", "tag", "x", "y", "z",
    "length", "width", "height", "theta", "v_x", "v_y", "intersect_id",
)
COOPERATIVE_EXTRA_COLUMNS: tuple[str, ...] = ("vic_tag", "from_side", "car_side_id", "road_side_id")
COOPERATIVE_COLUMNS: tuple[str, ...] = TRAJECTORY_COLUMNS + COOPERATIVE_EXTRA_COLUMNS
TRAFFIC_LIGHT_COLUMNS: tuple[str, ...] = (
    "city", "timestamp", "x", "y", "direction", "lane_id",
    "color_1", "remain_1", "color_2", "remain_2", "color_3", "remain_3", "intersect_id",
)
TRAJECTORY_FLOAT_COLUMNS: tuple[str, ...] = (
    "timestamp", "x", "y", "z", "length", "width", "height", "theta", "v_x", "v_y",
)
LINE_COLUMN = "line"

# Enum names are the strings written in the files (upper case). Readers match them
# case-insensitively, because the dataset's own README spells some in title case.
TYPE_CODES: dict[str, int] = {e.name: int(e) for e in AgentType}
SUB_TYPE_CODES: dict[str, int] = {e.name: int(e) for e in SubType}
TAG_CODES: dict[str, int] = {e.name: int(e) for e in Tag}
LIGHT_CODES: dict[str, int] = {e.name: int(e) for e in LightColor if e is not LightColor.UNKNOWN}
LANE_TYPE_CODES: dict[str, int] = {e.name: int(e) for e in LaneType}
TURN_CODES: dict[str, int] = {e.name: int(e) for e in TurnDirection}

# Views of a cooperative fragment and the folder each lives in.
VIEW_FOLDERS: dict[str, str] = {
    "vehicle": "vehicle-trajectories",
    "infrastructure": "infrastructure-trajectories",
    "cooperative": "cooperative-trajectories",
    "traffic_light": "traffic-light",
}
COOPERATIVE_ROOT = "cooperative-vehicle-infrastructure"
MAPS_FOLDER = "maps"
SPLITS: tuple[str, ...] = ("train", "val", "test_obs")
