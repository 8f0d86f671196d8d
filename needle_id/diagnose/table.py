"""The residual table: one row per condition x depth (x repeat), the input of every "where" function.

Columns (SI):

=================  ==========================================================
condition          condition name
role               ``"calibration"`` or ``"validation"`` (held out)
depth_m            tip depth
measured_m         measured tip deflection (mean over repeats, or one repeat)
simulated_m        model prediction
sigma_m            repeat spread (std over repeats) at that depth
velocity_m_s       insertion velocity
rotation_depths_m  tuple of rotation depths
template           template used
repeat             repeat index, -1 for the mean curve
residual_m         measured minus simulated (added by :func:`make_residual_table`)
=================  ==========================================================
"""

from __future__ import annotations

from typing import Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from ..errors import ParameterError

__all__ = ["COLUMNS", "make_residual_table", "bevel_sign", "distance_after_rotation"]

COLUMNS = ("condition", "role", "depth_m", "measured_m", "simulated_m", "sigma_m", "velocity_m_s",
           "rotation_depths_m", "template", "repeat")


def make_residual_table(rows: pd.DataFrame | Iterable[Mapping]) -> pd.DataFrame:
    """Check the columns, add ``residual_m`` and sort by condition and depth.

    Raises
    ------
    ParameterError
        When a column is missing, a role is unknown or a value is not finite.
    """
    df = pd.DataFrame(rows).copy()
    if "repeat" not in df:
        df["repeat"] = -1
    missing = [c for c in COLUMNS if c not in df]
    if missing:
        raise ParameterError(f"residual table: missing column(s) {missing}")
    bad = sorted(set(df["role"]) - {"calibration", "validation"})
    if bad:
        raise ParameterError(f"residual table: unknown role(s) {bad}; use 'calibration' or 'validation'")
    df["rotation_depths_m"] = [tuple(float(x) for x in r) for r in df["rotation_depths_m"]]
    for c in ("depth_m", "measured_m", "simulated_m", "sigma_m", "velocity_m_s"):
        df[c] = df[c].astype(float)
        if not np.all(np.isfinite(df[c])):
            raise ParameterError(f"residual table: column {c!r} has non-finite values")
    df["residual_m"] = df["measured_m"] - df["simulated_m"]
    return df.sort_values(["condition", "repeat", "depth_m"], kind="stable").reset_index(drop=True)


def bevel_sign(depth_m: np.ndarray, rotation_depths_m: Sequence[float]) -> np.ndarray:
    """+1 before the first rotation, flipping sign at every 180-degree rotation."""
    d = np.asarray(depth_m, float)
    n = np.zeros(d.shape, int)
    for r in rotation_depths_m:
        n += d >= r
    return np.where(n % 2 == 0, 1.0, -1.0)


def distance_after_rotation(depth_m: np.ndarray, rotation_depths_m: Sequence[float]) -> np.ndarray:
    """Depth travelled since the last rotation [m]; NaN before the first (or with none)."""
    d = np.asarray(depth_m, float)
    out = np.full(d.shape, np.nan)
    for r in sorted(rotation_depths_m):
        out = np.where(d >= r, d - r, out)
    return out
