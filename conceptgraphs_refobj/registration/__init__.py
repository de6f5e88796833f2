"""Registrars (pure: arrays in, RegistrationResult out) and the shared scorer."""

from .base import RegistrationResult, Registrar, Scorer

__all__ = ["RegistrationResult", "Registrar", "Scorer"]
