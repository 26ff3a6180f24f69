"""A table printer the benches share: rows of dicts as a pipe-separated table under a ``##`` title."""

from __future__ import annotations

from typing import Any


def print_rows(rows: list[dict[str, Any]], title: str) -> None:
    """Print ``rows`` under ``## title``: one column per key (first-seen order), floats to 4 digits."""
    print(f"\n## {title}")
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    print(" | ".join(keys))
    for r in rows:
        print(" | ".join(f"{r[k]:.4g}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys))
