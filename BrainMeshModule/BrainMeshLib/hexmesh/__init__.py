"""Structured hexahedral vessel meshes swept along the centerlines, and their quality."""
