"""How the reports write a figure: a fraction as a percentage, a paired difference as signed points with its interval
(the selection, planning and track reports share them)."""

from __future__ import annotations

import numpy as np


def signed_points(d: dict, unit: str = "") -> str:
    """A paired difference {difference, low, high} (fractions) as signed points with its interval: ``+16.7 [+0.0, +50.0]``."""
    return f"{100 * d['difference']:+.1f}{unit} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}]"


def pct(x, unit: str = "") -> str:
    """A fraction as a percentage with one decimal; a dash for a missing value (None or NaN)."""
    return "–" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{100 * x:.1f}{unit}"
