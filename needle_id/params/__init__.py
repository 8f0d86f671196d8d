"""Parameter sets (frozen dataclasses, SI units) and cited literature presets."""

from .needle import NeedleParams
from .presets import (
    PAPER,
    carrier_preset,
    needle_preset,
    needle_preset_names,
    template_preset,
    tissue_preset,
    tissue_preset_names,
)
from .rig import CarrierParams, TemplateParams
from .tissue import LuGreParams, TissueParams

__all__ = [
    "NeedleParams",
    "TissueParams",
    "LuGreParams",
    "TemplateParams",
    "CarrierParams",
    "PAPER",
    "needle_preset",
    "tissue_preset",
    "template_preset",
    "carrier_preset",
    "needle_preset_names",
    "tissue_preset_names",
]
