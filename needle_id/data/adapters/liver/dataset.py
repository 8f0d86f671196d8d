"""The liver dataset folder and its trials."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ....errors import DatasetError, ParameterError

from ._files import DEFAULT_ROOT, N_SAMPLED, _LIVER1_LAST, _NAME_RE, _read_metadata
from .experiments import LiverTrial

__all__ = ["LiverDataset", "open_liver_dataset"]

@dataclass(frozen=True)
class LiverDataset:
    """The dataset folder and its trials.

    Iterating over it, or ``len()``, covers the sampled trials only.

    Attributes
    ----------
    root : pathlib.Path
        The dataset folder (only ever read).
    all_trials : tuple of LiverTrial
        Every ``DataN`` folder, sorted by N.
    """

    root: Path
    all_trials: tuple[LiverTrial, ...] = field(repr=False)

    def trials(self, kind: Literal["sampled", "digitised", "all"] = "sampled"
               ) -> tuple[LiverTrial, ...]:
        """Trials of one kind, sorted by index.

        Parameters
        ----------
        kind : {"sampled", "digitised", "all"}
            ``"sampled"`` (default) gives the 39 recordings Data0-38.
        """
        if kind == "all":
            return self.all_trials
        if kind not in ("sampled", "digitised"):
            raise ParameterError(f"kind must be 'sampled", "digitised' or 'all', got {kind!r}")
        return tuple(tr for tr in self.all_trials if tr.kind == kind)

    def trial(self, name: str | int) -> LiverTrial:
        """Return one trial by name (``"Data5"``) or index (``5``).

        Raises
        ------
        DatasetError
            If there is no such trial.
        """
        key = f"Data{name}" if isinstance(name, int) else str(name)
        for tr in self.all_trials:
            if tr.name == key:
                return tr
        raise DatasetError(f"no trial {key!r} (have {self.all_trials[0].name}..."
                           f"{self.all_trials[-1].name})" if self.all_trials else
                           f"no trial {key!r}", path=self.root)

    def __iter__(self) -> Iterator[LiverTrial]:
        return iter(self.trials())

    def __len__(self) -> int:
        return len(self.trials())


def open_liver_dataset(root: Path | str = DEFAULT_ROOT) -> LiverDataset:
    """Open the liver dataset folder and list its trials.

    Parameters
    ----------
    root : path-like
        The ``liver-axial-force`` folder.

    Returns
    -------
    LiverDataset

    Raises
    ------
    DatasetError
        If the folder does not exist or holds no ``DataN`` folder, or the JSON of a
        sampled trial is unreadable (a digitised trace's unreadable JSON is recorded
        in ``LiverTrial.problem`` instead).
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError("dataset folder not found", path=root)
    found: list[tuple[int, Path]] = []
    for p in root.iterdir():
        m = _NAME_RE.match(p.name)
        if m and p.is_dir():
            found.append((int(m.group(1)), p))
    if not found:
        raise DatasetError("no DataN trial folders", path=root)
    trials: list[LiverTrial] = []
    for idx, folder in sorted(found):
        if idx < N_SAMPLED:
            trials.append(LiverTrial(name=folder.name, index=idx, kind="sampled",
                                     liver=1 if idx <= _LIVER1_LAST else 2, folder=folder,
                                     metadata=_read_metadata(folder)))
        else:
            try:
                meta, problem = _read_metadata(folder), None
            except DatasetError as exc:
                meta, problem = None, str(exc)
            trials.append(LiverTrial(name=folder.name, index=idx, kind="digitised", liver=None,
                                     folder=folder, metadata=meta, problem=problem))
    return LiverDataset(root=root, all_trials=tuple(trials))
