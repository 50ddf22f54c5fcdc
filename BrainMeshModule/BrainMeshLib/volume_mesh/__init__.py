"""Surfaces to a labelled tetrahedral head mesh, its quality measures and the mesh file formats."""
