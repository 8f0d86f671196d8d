"""Exception and warning types shared across needle-id.

Every error raised for bad user input derives from :class:`NeedleIdError`, so the
command line can turn it into a one-line message and a non-zero exit code.
"""

from __future__ import annotations

__all__ = [
    "NeedleIdError",
    "ParameterError",
    "ProfileError",
    "ImplausibleForceError",
    "DatasetError",
    "DataWarning",
    "StageError",
    "PresetWarning",
    "ImplausibleForceWarning",
]


class NeedleIdError(Exception):
    """Base class of all errors needle-id raises for bad input."""


class ParameterError(NeedleIdError, ValueError):
    """A physical or numerical parameter is outside its allowed range."""


class ProfileError(NeedleIdError, ValueError):
    """An insertion profile or rotation schedule is invalid."""


class ImplausibleForceError(NeedleIdError, ValueError):
    """A derived force (e.g. the fracture cutting force) is physically implausible."""


class DatasetError(NeedleIdError, ValueError):
    """A raw dataset file or manifest is unreadable or invalid.

    The message always names the file (and row or column where it applies).
    """

    def __init__(self, message: str, *, path: object = None) -> None:
        super().__init__(f"{path}: {message}" if path is not None else message)
        self.path = path


class StageError(NeedleIdError, RuntimeError):
    """A pipeline stage failed; the message names the stage and its input."""


class DataWarning(UserWarning):
    """Suspicious but usable data (saturation, large offset, clipped frames...)."""


class PresetWarning(UserWarning):
    """A literature preset contains printed values that are inconsistent."""


class ImplausibleForceWarning(UserWarning):
    """A derived force is implausible but the user asked to continue."""
