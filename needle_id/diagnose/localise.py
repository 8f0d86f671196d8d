"""Where the model misses: residual statistics sliced along the experiment's axes.

Pure functions of a residual table (:mod:`needle_id.diagnose.table`); results
in SI units.  The noise floor of a condition is the RMS repeat spread
``sqrt(mean(sigma^2))``: a gap inside it is not a gap.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .table import distance_after_rotation

__all__ = ["slice_stats", "residual_map", "noise_floor_gap", "SLICES", "rms"]

#: slicing axes understood by :func:`slice_stats`
SLICES = ("role", "condition", "velocity", "depth_window", "after_rotation", "phase", "template")


def rms(x: np.ndarray) -> float:
    """Root mean square (NaN for no values)."""
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def _labels(df: pd.DataFrame, by: str, window_m: float) -> pd.Series:
    if by == "role":
        return df["role"]
    if by == "condition":
        return df["condition"]
    if by == "template":
        return df["template"].map({True: "template", False: "free"})
    if by == "velocity":
        return (1e3 * df["velocity_m_s"]).map(lambda v: f"{v:g} mm/s")
    if by == "depth_window":
        lo = np.floor(df["depth_m"] / window_m) * window_m
        return lo.map(lambda a: f"{1e3 * a:03.0f}-{1e3 * (a + window_m):03.0f} mm")
    if by == "after_rotation":
        out = []
        for d, rot in zip(df["depth_m"], df["rotation_depths_m"]):
            if not rot:
                out.append("no rotation")
                continue
            a = float(distance_after_rotation(np.array([d]), rot)[0])
            if not np.isfinite(a):
                out.append("before 1st rotation")
            elif a < 0.01:
                out.append("0-10 mm after")
            elif a < 0.03:
                out.append("10-30 mm after")
            else:
                out.append(">30 mm after")
        return pd.Series(out, index=df.index)
    if by == "phase":
        frac = df["depth_m"] / df.groupby("condition")["depth_m"].transform("max")
        return pd.cut(frac, [-np.inf, 0.2, 0.8, np.inf], labels=["entry (first 20 %)", "middle",
                                                                  "end (last 20 %)"]).astype(str)
    raise ValueError(f"slice_stats: unknown slice {by!r}; choose from {SLICES}")


def slice_stats(table: pd.DataFrame, by: str, *, window_m: float = 0.02, role: str | None = None,
                by_role: bool = False) -> pd.DataFrame:
    """RMSE, bias (mean residual), noise floor and count per slice.

    Parameters
    ----------
    table : DataFrame
        Residual table.
    by : str
        One of :data:`SLICES`.
    window_m : float
        Depth window width for ``by="depth_window"``.
    role : str, optional
        Keep only ``"calibration"`` or ``"validation"`` rows.
    by_role : bool
        Report calibration and held-out rows apart (adds a ``role`` column).
    """
    df = table[table["repeat"] == -1] if (table["repeat"] == -1).any() else table
    if role is not None:
        df = df[df["role"] == role]
    if df.empty:
        return pd.DataFrame(columns=["slice", "n", "rmse_m", "bias_m", "noise_floor_m", "rmse_over_floor"])
    lab = _labels(df, by, window_m)
    keys = [df["role"], lab] if by_role and by != "role" else [lab]
    rows = []
    for key, g in df.groupby(keys, sort=True):
        key = key if isinstance(key, tuple) else (key,)
        fl = rms(g["sigma_m"])
        r = rms(g["residual_m"])
        row = dict(role=str(key[0])) if len(key) == 2 else {}
        row.update(slice=str(key[-1]), n=int(len(g)), rmse_m=r, bias_m=float(g["residual_m"].mean()),
                   noise_floor_m=fl, rmse_over_floor=r / fl if fl > 0 else float("inf"))
        rows.append(row)
    return pd.DataFrame(rows)


def residual_map(table: pd.DataFrame, window_m: float = 0.01) -> pd.DataFrame:
    """Mean residual [m] in depth windows (rows, lower edge in m) x conditions (columns)."""
    df = table[table["repeat"] == -1] if (table["repeat"] == -1).any() else table
    lo = np.floor(df["depth_m"] / window_m + 1e-9) * window_m
    return df.assign(depth_window_m=lo.round(9)).pivot_table(index="depth_window_m", columns="condition",
                                                             values="residual_m", aggfunc="mean")


def noise_floor_gap(table: pd.DataFrame) -> pd.DataFrame:
    """Per condition: RMSE, bias, final-tip error, noise floor, and the gap beyond the noise.

    ``gap_beyond_noise_m = sqrt(max(RMSE^2 - floor^2, 0))``; ``is_gap`` when the
    RMSE exceeds the floor.  One row per condition, with its role.
    """
    df = table[table["repeat"] == -1] if (table["repeat"] == -1).any() else table
    rows = []
    for name, g in df.groupby("condition", sort=False):
        g = g.sort_values("depth_m")
        r, fl = rms(g["residual_m"]), rms(g["sigma_m"])
        rows.append(dict(condition=name, role=g["role"].iloc[0], n=int(len(g)), rmse_m=r,
                         bias_m=float(g["residual_m"].mean()), final_error_m=float(g["residual_m"].iloc[-1]),
                         noise_floor_m=fl, ratio=r / fl if fl > 0 else float("inf"),
                         gap_beyond_noise_m=float(np.sqrt(max(r * r - fl * fl, 0.0))), is_gap=bool(r > fl)))
    return pd.DataFrame(rows)
