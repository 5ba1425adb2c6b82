"""The one writer of ``docs/benchmarks.md`` sections (each benchmark owns one ``## `` section)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["BENCHMARKS_DOC", "write_section"]

BENCHMARKS_DOC = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"
INTRO = (
    "# Benchmarks\n\n"
    "Speed and scaling measurements of the testbed, one section per component; each section is written by\n"
    "its benchmark script (`python -m benchmarks.NAME`). Figures are wall times on the machine named in the\n"
    "section; re-run the script to refresh them.\n"
)


def write_section(heading: str, body: str, path: Path = BENCHMARKS_DOC) -> None:
    """Replace the section headed ``heading`` (e.g. ``"## Estimators"``) with ``body``, or append it.

    The section runs from its heading to the next ``## `` heading; the rest of the file is left as it is.
    """
    text = path.read_text() if path.exists() else INTRO
    section = f"{heading}\n\n{body.strip()}\n"
    lines = text.splitlines(keepends=True)
    start = next((i for i, ln in enumerate(lines) if ln.rstrip() == heading), None)
    if start is None:
        new = text.rstrip("\n") + "\n\n" + section
    else:
        end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
        tail = "".join(lines[end:])
        new = "".join(lines[:start]) + section + ("\n" + tail if tail else "")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(new)
