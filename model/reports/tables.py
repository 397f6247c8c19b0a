"""One table format for every benchmark script: figure, value, note."""

from __future__ import annotations


def print_table(rows: list[tuple[str, float, str]], title: str = "figure", digits: int = 2) -> None:
    w = max(len(title), *(len(r[0]) for r in rows))
    print(f"{title:<{w}}  {'value':>9}  note")
    for name, v, note in rows:
        print(f"{name:<{w}}  {v:9.{digits}f}  {note}")


def print_grid(rows: list[tuple], header: tuple[str, ...], digits: int = 2) -> None:
    """Any columns: numbers rounded to ``digits``, everything left-aligned under its header."""
    cells = [[f"{v:.{digits}f}" if isinstance(v, float) else str(v) for v in r] for r in rows]
    w = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(header)]
    print("  ".join(f"{h:<{w[i]}}" for i, h in enumerate(header)))
    for c in cells:
        print("  ".join(f"{v:<{w[i]}}" for i, v in enumerate(c)))
