"""Meshes from the field, accuracy metrics against the simulator's geometry, held-out
reports and figures."""
