"""Reports from results: the evaluation and planning reports, the tracks table and the shared
formatters."""
