"""One table format for every benchmark script: figure, value, note."""

from __future__ import annotations


def print_table(rows: list[tuple[str, float, str]], title: str = "figure", digits: int = 2) -> None:
    w = max(len(title), *(len(r[0]) for r in rows))
    print(f"{title:<{w}}  {'value':>9}  note")
    for name, v, note in rows:
        print(f"{name:<{w}}  {v:9.{digits}f}  {note}")
