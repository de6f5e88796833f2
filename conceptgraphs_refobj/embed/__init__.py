"""Embedders: one interface, several encoders. Heavy models load on first use."""

from .base import Embedder

__all__ = ["Embedder"]
