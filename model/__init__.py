"""Training and evaluation stage (torch): the ActLoc model, baselines, planning, metrics. Consumes storage versions only."""
