"""Shared, frozen result types of the identification fits.

Every fit of :mod:`needle_id.identify` returns a subclass of :class:`FitResult`:
a parameter table (value, standard error, unit, 95 % profile-likelihood interval,
identifiability flag), the correlation matrix of the varied parameters, the RMSE
of the fit in the unit of the fitted signal and the number of fitted points.
``to_pandas()`` and ``to_dict()`` (plain JSON types) export it;
:func:`markdown_report` turns one or more results into a short Markdown report.

A parameter that the data cannot determine is reported with ``value=None`` and
``identifiable=False`` and a note saying why; it is never given a number.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ..errors import ParameterError

if TYPE_CHECKING:  # pragma: no cover
    import pandas as pd
    from matplotlib.axes import Axes

__all__ = [
    "PARAMETER_COLUMNS",
    "parameter_table",
    "FitResult",
    "ParameterEstimate",
    "correlation_from_covariance",
    "markdown_report",
]


@dataclass(frozen=True)
class ParameterEstimate:
    """One identified parameter.

    Parameters
    ----------
    name : str
        Parameter name (SI unit suffix in the name where it helps).
    value : float or None
        Best estimate; ``None`` when the parameter is not identifiable.
    stderr : float or None
        One standard error from the covariance of the fit (``None`` if unknown).
    unit : str
        Unit of ``value`` and ``stderr``.
    ci95 : tuple of (float or None, float or None)
        95 % profile-likelihood interval; ``None`` ends where the profile was
        not computed, ``inf`` where it reached a bound (one-sided interval).
    identifiable : bool
        False when the data cannot determine the parameter.
    vary : bool
        False for a parameter held fixed during the fit.
    note : str
        Why a parameter is flagged, or how it was obtained.
    """

    name: str
    value: float | None
    stderr: float | None
    unit: str
    ci95: tuple[float | None, float | None] = (None, None)
    identifiable: bool = True
    vary: bool = True
    note: str = ""

    @property
    def relative_stderr(self) -> float | None:
        """``stderr / |value|`` or ``None``."""
        if self.value is None or self.stderr is None or self.value == 0.0:
            return None
        return abs(self.stderr / self.value)

    def covers(self, truth: float, n_sigma: float = 2.0) -> bool:
        """True when ``|value - truth| <= n_sigma * stderr``."""
        if self.value is None or self.stderr is None or not math.isfinite(self.stderr):
            return False
        return abs(self.value - truth) <= n_sigma * self.stderr

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (``inf`` and ``nan`` become ``None``)."""
        return {"name": self.name, "value": _clean(self.value), "stderr": _clean(self.stderr),
                    "unit": self.unit, "ci95": [_clean(self.ci95[0]), _clean(self.ci95[1])],
                    "ci95_one_sided": [c is not None and math.isinf(c) for c in self.ci95],
                    "identifiable": self.identifiable, "vary": self.vary, "note": self.note}


def _clean(x: float | None) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


@dataclass(frozen=True, eq=False, kw_only=True)
class FitResult:
    """Base of all fit results (frozen).

    Parameters
    ----------
    model : str
        Name of the fitted model.
    parameters : tuple of ParameterEstimate
        Parameter table.
    correlation_names : tuple of str
        Names labelling the rows/columns of ``correlation``.
    correlation : ndarray
        Correlation matrix of the varied parameters (NaN where unknown).
    rmse : float
        Root-mean-square residual of the fit, in ``rmse_unit``.
    rmse_unit : str
        Unit of the RMSE.
    n_points : int
        Number of fitted data points.
    success : bool
        Whether the optimiser reported success.
    message : str
        Optimiser message.
    notes : tuple of str
        Findings and warnings to show the user.
    """

    model: str
    parameters: tuple[ParameterEstimate, ...]
    correlation_names: tuple[str, ...]
    correlation: NDArray = field(repr=False)
    rmse: float
    rmse_unit: str
    n_points: int
    success: bool = True
    message: str = ""
    notes: tuple[str, ...] = ()

    def __getitem__(self, name: str) -> ParameterEstimate:
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(f"{self.model}: no parameter {name!r}; have "
                       f"{[p.name for p in self.parameters]}")

    def value(self, name: str) -> float:
        """Value of an identifiable parameter; raises if it is not identifiable."""
        p = self[name]
        if p.value is None:
            raise ParameterError(f"{self.model}: {name} is not identifiable ({p.note})")
        return float(p.value)

    @property
    def identifiable(self) -> dict[str, bool]:
        """Identifiability flag by parameter name."""
        return {p.name: p.identifiable for p in self.parameters}

    def to_pandas(self) -> pd.DataFrame:
        """Parameter table in the common layout :data:`PARAMETER_COLUMNS` (one row per parameter).

        ``method`` is the fitted model; a parameter held fixed says so in ``note``.
        """
        rows = [dict(parameter=p.name, value=p.value, stderr=p.stderr, ci95_low=p.ci95[0], ci95_high=p.ci95[1],
                     unit=p.unit, identifiable=p.identifiable, method=self.model,
                     note=p.note if p.vary else ("held fixed" + (f"; {p.note}" if p.note else "")))
                for p in self.parameters]
        return parameter_table(rows)

    def correlation_frame(self) -> pd.DataFrame:
        """Correlation matrix as a labelled DataFrame."""
        import pandas as pd

        return pd.DataFrame(np.asarray(self.correlation), index=list(self.correlation_names),
                            columns=list(self.correlation_names))

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON dictionary (values, uncertainties, units, correlations, notes)."""
        corr = [[_clean(c) for c in row] for row in np.asarray(self.correlation, dtype=float)]
        return {"model": self.model,
                    "parameters": {p.name: p.to_dict() for p in self.parameters},
                    "correlation": {"names": list(self.correlation_names), "matrix": corr},
                    "rmse": _clean(self.rmse), "rmse_unit": self.rmse_unit, "n_points": int(self.n_points),
                    "success": bool(self.success), "message": self.message, "notes": list(self.notes)}

    def plot(self, ax: Axes | None = None) -> Axes:
        """Plot data and model (implemented by the subclasses)."""
        raise NotImplementedError(f"{type(self).__name__} has no plot")


#: Columns of every parameter table (force fits, final fit, ``needle_id.fit``).
PARAMETER_COLUMNS = ("parameter", "value", "stderr", "ci95_low", "ci95_high", "unit", "identifiable",
                     "method", "note")


def parameter_table(rows: list[dict[str, Any]]) -> pd.DataFrame:
    """A DataFrame with exactly :data:`PARAMETER_COLUMNS` (missing entries become None)."""
    import pandas as pd

    return pd.DataFrame([{c: r.get(c) for c in PARAMETER_COLUMNS} for r in rows], columns=list(PARAMETER_COLUMNS))


def correlation_from_covariance(cov: NDArray | None, n: int) -> NDArray:
    """Correlation matrix from a covariance matrix (NaN-filled ``n x n`` if ``cov`` is None)."""
    if cov is None:
        return np.full((n, n), np.nan)
    cov = np.asarray(cov, dtype=float)
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        corr = cov / np.outer(sd, sd)
    corr[~np.isfinite(corr)] = np.nan
    return corr


def _fmt(x: float | None, digits: int = 4) -> str:
    if x is None:
        return "-"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:.{digits}g}"


def markdown_report(title: str, fits: Mapping[str, FitResult], *,
                    extra: Sequence[str] = ()) -> str:
    """Short Markdown report of one or more fits.

    Parameters
    ----------
    title : str
        Heading.
    fits : mapping of str to FitResult
        Section name -> result.
    extra : sequence of str
        Additional paragraphs (provenance, inputs, plot file names...).

    Returns
    -------
    str
        The Markdown text.
    """
    out = [f"# {title}", ""]
    for section, fit in fits.items():
        out += [f"## {section}: {fit.model}", "",
                f"RMSE {_fmt(fit.rmse)} {fit.rmse_unit} over {fit.n_points} points; "
                f"optimiser: {'converged' if fit.success else 'NOT converged'} {fit.message}".rstrip(),
                "", "| parameter | value | stderr | unit | 95 % profile interval | identifiable | note |",
                "|---|---|---|---|---|---|---|"]
        for p in fit.parameters:
            ci = f"[{_fmt(p.ci95[0])}, {_fmt(p.ci95[1])}]" if p.ci95 != (None, None) else "-"
            val = _fmt(p.value) if p.value is not None else "not identifiable"
            out.append(f"| {p.name} | {val} | {_fmt(p.stderr, 2)} | {p.unit} | {ci} | "
                       f"{'yes' if p.identifiable else 'NO'} | {p.note} |")
        names = list(fit.correlation_names)
        if names:
            out += ["", "Correlations:", "", "| | " + " | ".join(names) + " |",
                    "|---" * (len(names) + 1) + "|"]
            for name, row in zip(names, np.asarray(fit.correlation, dtype=float)):
                out.append(f"| {name} | " + " | ".join(
                    "-" if not np.isfinite(c) else f"{c:+.2f}" for c in row) + " |")
        if fit.notes:
            out += [""] + [f"- {n}" for n in fit.notes]
        out.append("")
    out += list(extra)
    return "\n".join(out).rstrip() + "\n"


# ---- shared input checks and signal helpers (private) -------------------------------

def _check_series(what: str, min_points: int, **arrays: Any) -> tuple[NDArray, ...]:
    """Validate equally long, finite 1-D series; the first one must be strictly increasing time."""
    out = []
    n = None
    for name, a in arrays.items():
        arr = np.asarray(a, dtype=float)
        if arr.ndim != 1:
            raise ParameterError(f"{what}: {name} must be 1-D, got shape {arr.shape}")
        if n is None:
            n = arr.size
        elif arr.size != n:
            raise ParameterError(f"{what}: {name} has {arr.size} samples but "
                                 f"{next(iter(arrays))} has {n}; all series must have the same length")
        bad = ~np.isfinite(arr)
        if bad.any():
            raise ParameterError(f"{what}: {name} contains {int(bad.sum())} NaN/inf value(s), "
                                 f"first at index {int(np.argmax(bad))}")
        out.append(arr)
    if n is None or n < min_points:
        raise ParameterError(f"{what}: {n} samples, need at least {min_points}")
    t = out[0]
    if np.any(np.diff(t) <= 0):
        raise ParameterError(f"{what}: time must be strictly increasing "
                             f"(first violation at index {int(np.argmax(np.diff(t) <= 0)) + 1})")
    return tuple(out)


def _uniform_dt(what: str, time_s: NDArray, tol: float = 0.01) -> float:
    """Sampling interval of a (nearly) uniformly sampled series."""
    dts = np.diff(time_s)
    dt = float(np.median(dts))
    if np.max(np.abs(dts - dt)) > tol * dt + 1e-12:
        raise ParameterError(f"{what}: sampling is not uniform (dt from {dts.min():.4g} to "
                             f"{dts.max():.4g} s); resample to a uniform time base first")
    return dt


def _savgol(x: NDArray, dt: float, window_s: float, deriv: int, polyorder: int = 3) -> NDArray:
    """Savitzky-Golay smoothing (deriv=0) or derivative of a uniformly sampled series."""
    from scipy.signal import savgol_filter

    n = max(polyorder + 2, round(window_s / dt))
    n += 1 - n % 2
    n = min(n, x.size - (1 - x.size % 2))
    return savgol_filter(x, n, polyorder, deriv=deriv, delta=dt, mode="interp")


def _constant_velocity_motion(what: str, time_s: NDArray, position_m: NDArray,
                              velocity_m_s: float) -> tuple[float, NDArray, NDArray, float]:
    """Sampling interval, velocity, moving mask and plateau velocity of a constant-velocity trial.

    The velocity is the Savitzky-Golay derivative (50 ms) of the position; "moving" is
    above half the velocity setting ``velocity_m_s`` [m/s] (at least 10 samples); the
    plateau is the median velocity of the moving part.
    """
    if not (velocity_m_s > 0 and math.isfinite(velocity_m_s)):
        raise ParameterError(f"{what}: velocity setting {velocity_m_s!r} must be > 0")
    dt = _uniform_dt(what, time_s)
    v = _savgol(position_m, dt, 0.05, 1)
    moving = v > 0.5 * velocity_m_s
    if moving.sum() < 10:
        raise ParameterError(f"{what}: the needle hardly moves (set {1e3 * velocity_m_s:g} mm/s)")
    return dt, v, moving, float(np.median(v[moving]))


def _longest_run(ok: NDArray) -> tuple[int, int] | None:
    """``(start, stop)`` of the longest run of ``True`` in ``ok`` (the first of equals), or None."""
    edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(int), 0]))
    runs = edges.reshape(-1, 2)
    if runs.size == 0:
        return None
    i0, i1 = runs[np.argmax(runs[:, 1] - runs[:, 0])]
    return int(i0), int(i1)


def _pre_motion_offset(force_N: NDArray, v: NDArray, position_m: NDArray, plateau_m_s: float,
                       moving: NDArray) -> tuple[float, bool]:
    """The sensor offset: median force at rest (below 5 % of the plateau, tip within 0.1 mm of
    the surface) before the motion starts; 0 when fewer than 20 such samples (second value False)."""
    pre = np.flatnonzero((np.abs(v) < 0.05 * plateau_m_s) & (position_m <= 1e-4))
    pre = pre[pre < np.argmax(moving)]
    found = pre.size >= 20
    return (float(np.median(force_N[pre])) if found else 0.0), bool(found)
