"""Training and evaluation stage (torch): the ActLoc model, its checkpoint registry, baselines, metrics, evaluation and
reports. Consumes storage versions only. Path planning is not built yet."""
