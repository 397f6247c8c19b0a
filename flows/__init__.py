"""Orchestration: the Prefect flows, their deployments and presets (the only place that knows Prefect)."""
