"""The report collects studies' tables and figures into Markdown and self-contained HTML.

Checked: the table of contents (every study and table heading, linked to an anchor the HTML defines), the
figures chosen by importance (heat maps, then the headline cases reflection / wheel failure / stuck magnetometer,
not alphabetically), the best cell of each row in bold by the table's rule (stated above it), no wrapped cells,
and the scenario as TOML with arrays on one line.
"""

import json
import re

import pandas as pd
import pytest

from studies import report
from testbed.scenario import Scenario, loads

TABLES = """## A study

### Attitude error RMS (deg), after the 300 s burn-in

| | a | b | c |
|---|---|---|---|
| nominal | 0.12 [0.10–0.15] | 0.10 [0.09–0.11] | 0.30 [0.2–0.4] |
| reflection | 5.1 [4–6] | – | 2.0<br>[1.9–2.1] |

### Detection: event-wise F0.5

| | a | b | c |
|---|---|---|---|
| reflection | 0.40 [0.3–0.5] | 0.90 [0.8–0.95] | 0.90 [0.85–0.92] |

### ANEES (1 = consistent; 6-dof NEES / 6)

| | a | b | c |
|---|---|---|---|
| nominal | 1.30 | 0.95 | 0.70 |

### Detection: fraction of steps flagged

| | a | b | c |
|---|---|---|---|
| nominal | 0.1 | 0.2 | 0.3 |
"""

#: Figure files in alphabetical order, which is not the order of importance.
FIGURES = ("a_summary", "error_bias_mag", "error_drift_sun_fine", "error_nominal", "error_reflection",
           "error_stuck_mag", "error_wheel_failure", "heatmap_rms")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("out")
    d = root / "exclusion_vs_robust"
    (d / "figures").mkdir(parents=True)
    (d / "tables.md").write_text(TABLES)
    pd.DataFrame({"case": ["nominal"] * 2, "seed": [0, 1], "pipeline": ["a", "a"], "status": ["ok", "ok"],
                  "versions": [json.dumps({"testbed": "0.1.0"})] * 2}).to_csv(d / "runs.csv", index=False)
    from studies.plotting import plt

    for name in FIGURES:
        fig, ax = plt.subplots(figsize=(2, 1))
        ax.plot([0, 1])
        fig.savefig(d / "figures" / f"{name}.png")
        plt.close(fig)
    md = report.main(["--root", str(root), "--out", str(root / "report")])
    return md.read_text(), md.with_suffix(".html").read_text()


def _section(md: str, heading: str) -> str:
    i = md.index(heading)
    j = md.find("\n#", i + len(heading))
    return md[i: j if j >= 0 else None]


def test_report_builds(built):
    text, html = built
    assert "#### Attitude error RMS" in text and "Seeds: 0, 1" in text
    assert "testbed 0.1.0" in text and "content hash" in text and "Not run" in text
    assert "<table>" in html and "data:image/png;base64," in html and "<td>0.70</td>" in html


def test_table_of_contents_links_every_heading(built):
    text, html = built
    toc = _section(text, "## Contents")
    for study in report.STUDIES:
        assert f"- [Study {study}](#study-{study})" in toc
    entry = "    - [Attitude error RMS (deg), after the 300 s burn-in](#attitude-error-rms-deg-after-the-300-s-burn-in)"
    assert entry in toc
    assert "- [Scenario (TOML)](#scenario-toml)" in toc
    anchors = re.findall(r"\(#([^)]+)\)", toc)
    ids = set(re.findall(r" id='([^']+)'", html))
    assert anchors and set(anchors) <= ids  # every TOC link lands on a heading of the HTML
    assert text.index("## Contents") < text.index("## Study")


def test_figures_by_importance_not_alphabetically(built):
    text, html = built
    shown = re.findall(r"!\[exclusion_vs_robust: ([^\]]+)\]", text)
    assert shown == ["heatmap_rms", "error_reflection", "error_wheel_failure", "error_stuck_mag", "a_summary",
                     "error_nominal"]
    assert len(shown) == report.MAX_FIGURES
    assert "2 more figures" in text and "`error_bias_mag.png`" in text and "`error_drift_sun_fine.png`" in text
    assert html.count("data:image/png;base64,") == report.MAX_FIGURES


def _rows(section: str) -> dict[str, list[str]]:
    out = {}
    for ln in section.splitlines():
        if ln.startswith("| ") and not ln.startswith("| |"):
            cells = [c.strip() for c in ln.strip().strip("|").split("|")]
            out[cells[0]] = cells[1:]
    return out


def test_best_cell_of_each_row_is_bold_by_the_stated_rule(built):
    text, _ = built
    rms = _section(text, "#### Attitude error RMS (deg)")
    assert "lowest is best" in rms
    r = _rows(rms)
    assert r["nominal"] == ["0.12 [0.10–0.15]", "**0.10 [0.09–0.11]**", "0.30 [0.2–0.4]"]
    assert r["reflection"] == ["5.1 [4–6]", "–", "**2.0 [1.9–2.1]**"]  # the "–" cell is no number
    f05 = _section(text, "#### Detection: event-wise F0.5")
    assert "highest is best" in f05
    assert _rows(f05)["reflection"] == ["0.40 [0.3–0.5]", "**0.90 [0.8–0.95]**", "**0.90 [0.85–0.92]**"]  # tie
    anees = _section(text, "#### ANEES")
    assert "closest to 1 is best" in anees
    assert _rows(anees)["nominal"] == ["1.30", "**0.95**", "0.70"]
    flagged = _section(text, "#### Detection: fraction of steps flagged")
    assert "**" not in flagged and "is best" not in flagged  # no rule: nothing marked


def test_no_wrapped_cells(built):
    text, html = built
    assert "<br" not in text and "<br" not in html
    assert re.search(r"td,th\{[^}]*white-space:nowrap", html)
    for ln in text.splitlines():
        if ln.startswith("|"):
            assert ln.endswith("|")  # each row whole on one line


def test_scenario_as_toml_with_arrays_on_one_line(built):
    text, html = built
    block = re.search(r"```toml\n(.*?)\n```", text, flags=re.S).group(1)
    assert loads(block) == Scenario()
    assert "inertia_kg_m2 = [[0.4, 0.0, 0.0], [0.0, 0.45, 0.0], [0.0, 0.0, 0.3]]" in block
    assert not any(re.fullmatch(r"\s*[-+0-9.e]+,?", ln) for ln in block.splitlines())  # no number alone
    assert "<pre>" in html and "inertia_kg_m2 = [[0.4, 0.0, 0.0]" in html
