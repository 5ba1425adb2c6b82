"""Collect the latest results of every study into one Markdown document and a self-contained HTML page.

``python -m studies.report [--root out] [--out out/report]``

Reads ``<root>/<study>/tables.md`` (and ``runs.csv`` for seeds and versions) of each study that has been run,
and the figures under ``<root>/<study>/figures/``; writes ``report.md`` (figures linked relative to the report)
and ``report.html`` (figures embedded as base64, no external files). The header states the scenario (the
thesis preset's content hash and TOML), the seeds of each study and the versions recorded in its rows.
"""

from __future__ import annotations

import argparse
import base64
import html
import json
import os
import re
import sys
from pathlib import Path

import pandas as pd

#: Studies in report order (those not run are listed as missing).
STUDIES = ("estimator_vs_anomaly", "exclusion_vs_robust", "thesis_results", "generic_vs_practical", "closed_loop")
MAX_FIGURES = 6


def _study_meta(d: Path) -> dict[str, str]:
    from studies._common import versions_line

    meta = {"seeds": "?", "versions": "?", "runs": "?", "modified": ""}
    runs = d / "runs.csv"
    if runs.exists():
        df = pd.read_csv(runs)
        if "seed" in df:
            meta["seeds"] = ", ".join(str(s) for s in sorted(df["seed"].unique()))
        meta["runs"] = f"{len(df)} ({int((df.get('status') == 'ok').sum())} ok)"
        if "versions" in df and len(df):
            try:
                json.loads(df["versions"].iloc[0])
                meta["versions"] = versions_line(df)  # every number-changing dependency and the commit
            except (TypeError, ValueError):
                pass
    return meta


def build(root: Path, out: Path) -> Path:
    """Write ``out/report.md`` and ``out/report.html``; return the Markdown path."""
    from studies._common import versions_line
    from testbed.scenario import Scenario, dumps

    out.mkdir(parents=True, exist_ok=True)
    sc = Scenario()
    parts = ["# Attitude-estimation and FDIR testbed: study report", "",
             f"Scenario: the thesis preset (`testbed.scenario.Scenario()`), content hash `{sc.content_hash()}`; "
             "each study's header states its run length, start and seeds. Evaluation seeds count from 0, FDIR "
             "training seeds from 10,000 (disjoint).", "",
             f"Report built with: {versions_line()}.", ""]
    figs: list[tuple[str, Path]] = []
    found = 0
    for name in STUDIES:
        d = root / name
        tables = d / "tables.md"
        parts.append(f"## Study `{name}`")
        parts.append("")
        if not tables.exists():
            parts.append(f"*Not run* (no `{tables}`); run `python -m studies.{name}`.")
            parts.append("")
            continue
        found += 1
        meta = _study_meta(d)
        parts.append(f"Seeds: {meta['seeds']}; runs: {meta['runs']}; versions: {meta['versions']}.")
        parts.append("")
        text = tables.read_text()
        text = re.sub(r"^(#+) ", lambda m: "#" * min(len(m.group(1)) + 1, 6) + " ", text, flags=re.M)
        parts.append(text)
        pngs = sorted((d / "figures").glob("*.png")) if (d / "figures").exists() else []
        for p in pngs[:MAX_FIGURES]:
            rel = os.path.relpath(p, out)
            parts.append(f"![{name}: {p.stem}]({rel})")
            figs.append((rel, p))
        if len(pngs) > MAX_FIGURES:
            parts.append(f"({len(pngs) - MAX_FIGURES} more figures in `{d / 'figures'}`)")
        parts.append("")
    parts += ["## Scenario (TOML)", "", "```toml", dumps(sc).strip(), "```", ""]
    md = "\n".join(parts) + "\n"
    md_path = out / "report.md"
    md_path.write_text(md)
    (out / "report.html").write_text(to_html(md, dict(figs)))
    if not found:
        print(f"report: no study results under {root}", file=sys.stderr)
    return md_path


def _inline(text: str) -> str:
    t = html.escape(text, quote=False)
    t = re.sub(r"`([^`]+)`", r"<code>\1</code>", t)
    t = re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", t)
    return re.sub(r"(?<!\w)\*([^*]+)\*(?!\w)", r"<i>\1</i>", t)


def to_html(md: str, images: dict[str, Path]) -> str:
    """A minimal Markdown → HTML conversion (headers, tables, code blocks, images, paragraphs), self-contained."""
    out = ["<!DOCTYPE html><html><head><meta charset='utf-8'><title>Study report</title><style>"
           "body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}table{border-collapse:collapse;"
           "font-size:12px;margin:0.5em 0}td,th{border:1px solid #ccc;padding:2px 6px}img{max-width:100%}"
           "pre{background:#f4f4f4;padding:0.5em;overflow:auto;font-size:11px}</style></head><body>"]
    lines = md.splitlines()
    i = 0
    while i < len(lines):
        ln = lines[i]
        if ln.startswith("```"):
            j = i + 1
            while j < len(lines) and not lines[j].startswith("```"):
                j += 1
            out.append("<pre>" + html.escape("\n".join(lines[i + 1:j])) + "</pre>")
            i = j + 1
            continue
        m = re.match(r"^(#{1,6}) (.*)", ln)
        if m:
            n = len(m.group(1))
            out.append(f"<h{n}>{_inline(m.group(2))}</h{n}>")
        elif ln.startswith("|"):
            rows = []
            while i < len(lines) and lines[i].startswith("|"):
                rows.append(lines[i])
                i += 1
            cells = [[c.strip() for c in r.strip().strip("|").split("|")] for r in rows]
            body = [r for k, r in enumerate(cells) if not (k == 1 and all(set(c) <= set("-:") for c in r))]
            out.append("<table>")
            for k, r in enumerate(body):
                tag = "th" if k == 0 else "td"
                out.append("<tr>" + "".join(f"<{tag}>{_inline(c)}</{tag}>" for c in r) + "</tr>")
            out.append("</table>")
            continue
        elif (m := re.match(r"^!\[([^\]]*)\]\(([^)]+)\)", ln)):
            p = images.get(m.group(2))
            if p is not None and p.exists():
                data = base64.b64encode(p.read_bytes()).decode()
                out.append(f"<p><img alt='{html.escape(m.group(1))}' src='data:image/png;base64,{data}'></p>")
        elif ln.strip():
            out.append(f"<p>{_inline(ln)}</p>")
        i += 1
    out.append("</body></html>")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> Path:
    ap = argparse.ArgumentParser(description="Collect every study's latest tables and figures into one report.")
    ap.add_argument("--root", type=Path, default=Path("out"), help="folder holding the studies' outputs")
    ap.add_argument("--out", type=Path, default=Path("out/report"))
    args = ap.parse_args(argv)
    if not args.root.is_dir():
        ap.error(f"--root: {args.root} is not a directory")
    path = build(args.root, args.out)
    print(f"wrote {path} and {path.with_suffix('.html')}", file=sys.stderr)
    return path


if __name__ == "__main__":
    main()
