"""Simulators for fts-guidance: batch (paper plant) and MAVLink vehicles."""
