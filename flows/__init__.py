"""Orchestration: the `actloc` CLI now; Prefect flows and deployments (the only place that knows Prefect)."""
