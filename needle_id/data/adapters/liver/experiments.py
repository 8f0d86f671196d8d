"""A trial (sampled or digitised) and its phases as experiments for the force pipelines."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ....errors import DatasetError, DataWarning, ParameterError

from ._files import LiverMetadata, _DISP_FILE, _FORCE_FILE, _KIND_TO_PHASE, _PHASE_TO_KIND, _read_sampled_cached, _stamp
from .phases import LiverPhases, PhaseDetection, detect_phases

__all__ = ["LiverExperiment", "LiverTrial"]


# ---------------------------------------------------------------------------
# experiments
# ---------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LiverExperiment:
    """One phase of a trial, as an experiment for the force pipelines.

    Attributes
    ----------
    trial : str
        Trial name (``"DataN"``).
    kind : {"cutting", "relaxation", "friction"}
        ``"cutting"`` is the insertion (cutting + friction), ``"relaxation"`` the
        hold, ``"friction"`` the retraction (friction only, negative force).
    phase : {"insertion", "hold", "retraction"}
        The phase it comes from.
    time_s : numpy.ndarray
        Sample times [s] (trial clock, not rebased; read-only).
    position_m : numpy.ndarray
        Stage position [m] (read-only).
    force_N : numpy.ndarray
        Axial force [N] as measured (read-only).
    velocity_m_s : float
        Phase mean velocity [m/s] (about +5e-3 insertion, 0 hold, -5e-3 retraction).
    depth_m : float
        Max depth of the trial (the hold plateau) [m].
    liver : int
        1 or 2.
    """

    trial: str
    kind: str
    phase: str
    time_s: np.ndarray = field(repr=False)
    position_m: np.ndarray = field(repr=False)
    force_N: np.ndarray = field(repr=False)
    velocity_m_s: float
    depth_m: float
    liver: int

    @property
    def duration_s(self) -> float:
        """Duration [s]."""
        return float(self.time_s[-1] - self.time_s[0])

    def to_pandas(self) -> pd.DataFrame:
        """Return the samples as a DataFrame ``time_s, position_m, force_N``."""
        return pd.DataFrame({"time_s": self.time_s, "position_m": self.position_m,
                             "force_N": self.force_N})


def _ro(a: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=np.float64, copy=True)
    out.setflags(write=False)
    return out


# ---------------------------------------------------------------------------
# trials and dataset
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class LiverTrial:
    """One folder ``DataN`` of the dataset.

    Attributes
    ----------
    name : str
        Folder name, ``"DataN"``.
    index : int
        N.
    kind : {"sampled", "digitised"}
        ``"sampled"`` for the 39 de Jong & Dankelman recordings (Data0-38),
        ``"digitised"`` for the traces digitised from other papers (Data39-42).
    liver : int or None
        1 (Data0-19) or 2 (Data20-38); ``None`` for digitised traces.
    folder : pathlib.Path
        The trial folder (only ever read).
    metadata : LiverMetadata or None
        Parsed JSON metadata; ``None`` only for a digitised trace whose JSON cannot
        be read (``problem`` says why).
    problem : str or None
        Why a digitised trace's metadata could not be read.
    """

    name: str
    index: int
    kind: str
    liver: int | None
    folder: Path
    metadata: LiverMetadata | None
    problem: str | None = None

    @property
    def force_path(self) -> Path:
        """``time_force.csv`` of this trial."""
        return self.folder / _FORCE_FILE

    @property
    def displacement_path(self) -> Path:
        """``time_displacement.csv`` of this trial."""
        return self.folder / _DISP_FILE

    def _require_sampled(self, what: str) -> None:
        if self.kind != "sampled":
            raise DatasetError(
                f"{what} needs a sampled recording; {self.name} is a trace digitised from a "
                "figure of another paper (irregular, non-monotonic abscissae, force and "
                "displacement on separate time bases): use load_traces()", path=self.folder)

    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self._require_sampled("load()")
        stamps = (_stamp(self.force_path), _stamp(self.displacement_path))
        return _read_sampled_cached(str(self.folder), stamps)

    def load(self) -> pd.DataFrame:
        """Read and validate the trial.

        Returns
        -------
        pandas.DataFrame
            Columns ``time_s`` [s], ``position_mm`` [mm] (units as found: the
            upstream README says metres, but the values reach ~85.3 for an 85 mm
            insertion) and ``force_N`` [N], one row per sample.

        Raises
        ------
        DatasetError
            Naming the file (and line) if a file is missing or empty, holds a
            missing or non-numeric value, its time is not strictly increasing, or the
            time columns of the two files disagree; also for digitised traces.

        Warns
        -----
        DataWarning
            If the sampling interval disagrees with the JSON sampling frequency.
        """
        t, x, f = self._arrays()
        fs = self.metadata.sampling_frequency_Hz if self.metadata else None
        if fs and t.size > 1:
            dt = float(np.median(np.diff(t)))
            if abs(dt * fs - 1.0) > 0.01:
                warnings.warn(f"{self.force_path}: sampling interval {dt:.6g} s disagrees with "
                              f"{fs:g} Hz in the metadata", DataWarning, stacklevel=2)
        return pd.DataFrame({"time_s": t.copy(), "position_mm": x.copy(), "force_N": f.copy()})

    def phases(self, settings: PhaseDetection | None = None) -> LiverPhases:
        """Detect the insertion, hold and retraction phases.

        Parameters
        ----------
        settings : PhaseDetection, optional
            Detector settings.

        Returns
        -------
        LiverPhases

        Raises
        ------
        DatasetError
            For unreadable files, digitised traces, or when a phase is not found.
        """
        t, x, _ = self._arrays()
        return detect_phases(t, x, settings=settings, trial=self.name,
                             source=self.displacement_path)

    def experiment(self, phase: str, settings: PhaseDetection | None = None) -> LiverExperiment:
        """One phase as an experiment for the force pipelines.

        Parameters
        ----------
        phase : str
            ``"insertion"``, ``"hold"`` or ``"retraction"``; or the experiment kind
            ``"cutting"``, ``"relaxation"`` or ``"friction"``.
        settings : PhaseDetection, optional
            Detector settings.

        Returns
        -------
        LiverExperiment
            ``kind`` ``"cutting"`` (insertion), ``"relaxation"`` (hold) or
            ``"friction"`` (retraction), with read-only SI arrays.
        """
        name = _KIND_TO_PHASE.get(phase, phase)
        if name not in _PHASE_TO_KIND:
            raise ParameterError(f"unknown phase {phase!r}; expected one of "
                                 f"{list(_PHASE_TO_KIND) + list(_KIND_TO_PHASE)}")
        t, x, f = self._arrays()
        ph = detect_phases(t, x, settings=settings, trial=self.name,
                           source=self.displacement_path)
        p = ph.phase(name)
        sl = p.slice
        return LiverExperiment(
            trial=self.name, kind=_PHASE_TO_KIND[name], phase=name,
            time_s=_ro(t[sl]), position_m=_ro(x[sl] * 1e-3), force_N=_ro(f[sl]),
            velocity_m_s=p.velocity_m_s, depth_m=ph.max_depth_m, liver=int(self.liver or 0))

    def experiments(self, settings: PhaseDetection | None = None) -> dict[str, LiverExperiment]:
        """All three experiments, keyed by kind (``cutting``, ``relaxation``, ``friction``)."""
        return {k: self.experiment(k, settings) for k in _KIND_TO_PHASE}

    def load_traces(self) -> dict[str, pd.DataFrame]:
        """Read the raw CSV files of the trial, without validation or unit conversion.

        Meant for the digitised traces (Data39-42), whose abscissae are irregular,
        repeated or non-monotonic and whose force and displacement were digitised
        separately.  Column names come from the JSON (``time``, ``displacement``,
        ``force``); values are as digitised, units not asserted (the upstream README
        says metres for Data41/42).

        Returns
        -------
        dict of str to pandas.DataFrame
            Keyed by file name.

        Raises
        ------
        DatasetError
            Naming the file if one cannot be read or parsed.
        """
        meas = (self.metadata.raw.get("Measurements", {}) if self.metadata else {}) or {}
        files = list(meas.get("Files Names", [])) or sorted(p.name for p in self.folder.glob("*.csv"))
        indep = list(meas.get("Indepedent Variables", []))
        dep = list(meas.get("Depedent Variables", []))

        def _col(label: str, default: str) -> str:
            return label.split()[0].lower() if label else default

        out: dict[str, pd.DataFrame] = {}
        for k, fname in enumerate(files):
            path = self.folder / fname
            if not path.is_file():
                raise DatasetError("file is missing", path=path)
            names = [_col(indep[k] if k < len(indep) else "", "x"),
                     _col(dep[k] if k < len(dep) else "", "y")]
            if names[0] == names[1]:
                names = ["x", "y"]
            try:
                df = pd.read_csv(path, header=None, names=names, dtype=np.float64,
                                 skipinitialspace=True)
            except (ValueError, pd.errors.ParserError, OSError) as exc:
                raise DatasetError(f"cannot read digitised trace: {exc}", path=path) from exc
            out[fname] = df
        return out
