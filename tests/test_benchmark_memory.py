"""The memory paragraph writer of ``benchmarks.estimators`` (issue 16 item 3): it rewrites that paragraph only."""

from benchmarks.estimators import HEADING, MEMORY_PARAGRAPH, write_memory_paragraph

DOC = f"""# Benchmarks

intro

{HEADING}

`python -m benchmarks.estimators` — table header.

| a | b |
|---|---|
| 1 | 2 |

MEKF whole replay 12 µs/step.

{MEMORY_PARAGRAPH}30-orbit MEKF worker: 606 MB (old).

## Factor graph

{MEMORY_PARAGRAPH}not this section's paragraph.
"""


def test_memory_paragraph_replaced_in_place_and_nothing_else(tmp_path):
    path = tmp_path / "benchmarks.md"
    path.write_text(DOC)
    new = f"{MEMORY_PARAGRAPH}30-orbit MEKF worker: 534 MB (new)."
    write_memory_paragraph(new, path)
    assert path.read_text() == DOC.replace(f"{MEMORY_PARAGRAPH}30-orbit MEKF worker: 606 MB (old).", new)


def test_memory_paragraph_appended_to_the_section_when_missing(tmp_path):
    path = tmp_path / "benchmarks.md"
    doc = DOC.replace(f"\n{MEMORY_PARAGRAPH}30-orbit MEKF worker: 606 MB (old).\n", "")
    path.write_text(doc)
    new = f"{MEMORY_PARAGRAPH}30-orbit MEKF worker: 534 MB (new)."
    write_memory_paragraph(new, path)
    out = path.read_text()
    section = out[out.index(HEADING):out.index("## Factor graph")]
    assert section.rstrip().endswith(new) and "MEKF whole replay 12 µs/step." in section
    assert out[out.index("## Factor graph"):] == doc[doc.index("## Factor graph"):]
