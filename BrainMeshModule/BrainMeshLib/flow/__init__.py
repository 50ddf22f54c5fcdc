"""Poiseuille network flow over the vessel graph and dye transport."""
