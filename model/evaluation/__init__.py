"""Scoring methods on a version's split: selection success per level with intervals and paired
differences, and the planners' evaluation."""
