"""Errors, atomic writes, progress, threads, the label table and mask helpers: what every stage uses."""
