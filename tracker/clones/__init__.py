"""Clones: building (guided PCA), the procedural speakers, ICT captures."""
