"""What every benchmark does with its table: write it to its results file, then print it."""

from __future__ import annotations

from pathlib import Path


def publish(out: Path, lines: list[str]) -> None:
    """Write ``lines`` to ``out`` (its directory created if needed) and print them."""
    text = "\n".join(lines)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(text)
