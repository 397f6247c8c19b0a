"""Pure pipeline stages (no Prefect): scenes, sampling, rendering, SfM."""
