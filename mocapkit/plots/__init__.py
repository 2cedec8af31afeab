"""Figures (matplotlib's Agg canvas: no display, no global pyplot state): motion clips as stick
figures and root paths (`motion`), AntMaze datasets over their maze (`antmaze`). Learning curves
are `mocapkit.train.curves` (every trainer writes them)."""
