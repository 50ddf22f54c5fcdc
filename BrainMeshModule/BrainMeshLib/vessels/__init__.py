"""Arteries and veins: vesselness, segmentation, centerlines, the vessel graph, named branches, surfaces."""
