"""Rigid co-registration of the modalities, station stitching and the labelled template (atlas)."""
