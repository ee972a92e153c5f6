"""The one grid: cells on multiples of the cell size, the canopy height model, gap filling, plan-view hulls
(:mod:`.raster`)."""
