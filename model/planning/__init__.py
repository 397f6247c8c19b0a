"""Viewpoint planning along a path: the planners, one path's plan, and the global-heatmap baseline."""
