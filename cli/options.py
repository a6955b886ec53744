"""Option parsing shared by the commands."""

from __future__ import annotations


def csv_list(text: str) -> tuple[str, ...]:
    """'Car, Cyclist,' -> ('Car', 'Cyclist')."""
    return tuple(t.strip() for t in text.split(",") if t.strip())
