"""The report collects studies' tables and figures into Markdown and self-contained HTML."""

import json

import pandas as pd

from studies import report


def test_report_builds(tmp_path):
    root = tmp_path / "out"
    d = root / "exclusion_vs_robust"
    (d / "figures").mkdir(parents=True)
    (d / "tables.md").write_text("## A study\n\n### RMS\n\n| | a | b |\n|---|---|---|\n| nominal | 0.1 | 0.2 |\n")
    pd.DataFrame({"case": ["nominal"] * 2, "seed": [0, 1], "pipeline": ["a", "a"], "status": ["ok", "ok"],
                  "versions": [json.dumps({"testbed": "0.1.0"})] * 2}).to_csv(d / "runs.csv", index=False)
    from studies.plotting import plt

    fig, ax = plt.subplots()
    ax.plot([0, 1])
    fig.savefig(d / "figures" / "f.png")
    plt.close(fig)
    md = report.main(["--root", str(root), "--out", str(root / "report")])
    text = md.read_text()
    assert "### A study" in text and "| nominal | 0.1 | 0.2 |" in text and "Seeds: 0, 1" in text
    assert "testbed 0.1.0" in text and "content hash" in text and "Not run" in text
    html = md.with_suffix(".html").read_text()
    assert "<table>" in html and "data:image/png;base64," in html and "<td>0.2</td>" in html
