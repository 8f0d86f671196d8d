"""Sim-to-real gap diagnosis: where the model misses, which effect explains it, how far the gap closes."""

from .effects import CATALOGUE, Effect, EffectParameter, get_effects, implemented_effects, pending_effects

__all__ = ["CATALOGUE", "Effect", "EffectParameter", "get_effects", "implemented_effects", "pending_effects"]
