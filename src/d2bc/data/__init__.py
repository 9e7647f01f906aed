"""Demonstrations on disk (zarr episode store) and the stacked-frame view training reads."""
