"""fts-guidance: finite-time observer and robust collision-avoidance law (Garg & Panagou)."""

__version__ = "0.1.0"
