"""The dataset table: one row per vehicle per recorded step.

Coordinates follow highway-env: x along the road [m], y across it [m], y pointing *down*
on screen. Headings are measured from +x towards +y [rad], wrapped to (-pi, pi].
"""

from __future__ import annotations

import numpy as np
import pandas as pd

#: Per-row label codes (MAAD's major label).
NORMAL, ABNORMAL, IGNORE = 0, 1, 2

#: Column name -> numpy dtype, in file order.
COLUMNS: dict[str, str] = {
    "episode_id": "int64",  # unique within a dataset
    "t": "int64",  # recorded step index within the episode
    "time_s": "float64",  # [s] t / policy_frequency
    "vehicle_id": "int64",  # stable within an episode (spawn order)
    "x": "float64",  # [m]
    "y": "float64",  # [m]
    "vx": "float64",  # [m/s] position difference over dt (shows slip); first row: velocity
    "vy": "float64",  # [m/s]
    "heading": "float64",  # [rad] body heading, wrapped to (-pi, pi]
    "speed": "float64",  # [m/s] signed body speed
    "on_road": "bool",  # centre on the paved surface (lanes, shoulders, divider)
    "crashed": "bool",
    "lane_from": "str",  # lane occupied by position (saber_sim.lanes), graph edge start
    "lane_to": "str",
    "lane_id": "int64",
    "front_x": "float64",
    "front_y": "float64",
    "front_ok": "bool",
    "left_x": "float64",
    "left_y": "float64",
    "left_ok": "bool",
    "right_x": "float64",
    "right_y": "float64",
    "right_ok": "bool",
    "label": "int8",  # 0 normal, 1 abnormal, 2 ignore
    "behavior": "str",  # "normal", or the acting vehicle's behaviour name on all its rows
    "intensity": "float64",  # behaviour intensity in [0, 1]; 0.0 for normal drivers
}

LANE_NODE_COLUMNS = (
    "front_x",
    "front_y",
    "front_ok",
    "left_x",
    "left_y",
    "left_ok",
    "right_x",
    "right_y",
    "right_ok",
)


def empty_table() -> pd.DataFrame:
    """A table with the dataset's columns and no rows."""
    return pd.DataFrame({c: pd.Series(dtype=d if d != "str" else object) for c, d in COLUMNS.items()})


def conform(df: pd.DataFrame) -> pd.DataFrame:
    """Return `df` with exactly the schema's columns, in order and with the schema's dtypes.

    Extra columns are kept after the schema's; a missing column is a ValueError naming it.
    """
    missing = [c for c in COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"table is missing columns {missing}; expected the saber-sim schema {list(COLUMNS)}")
    out = {}
    for c, d in COLUMNS.items():
        out[c] = df[c].astype(object if d == "str" else np.dtype(d)) if d != "str" else df[c].astype(str)
    extra = [c for c in df.columns if c not in COLUMNS]
    for c in extra:
        out[c] = df[c]
    return pd.DataFrame(out).reset_index(drop=True)
