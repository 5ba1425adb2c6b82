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
#: Figures shown per study (the rest are listed by name), chosen by :func:`figure_rank`.
MAX_FIGURES = 6
#: The headline anomaly cases, whose time series come right after the heat maps.
HEADLINE_CASES = ("reflection", "wheel_failure", "stuck_mag")

#: Which cell of a row is best, by the table's title (first match wins): higher for detection scores and
#: accuracies, closest to 1 for ANEES, lower for errors, metrics (angles), rates, delays, times and costs.
BEST_RULES: tuple[tuple[str, str], ...] = (
    (r"F0\.5|F1\b|recall|precision|accuracy|AUC|MCC", "highest"),
    (r"ANEES", "closest to 1"),
    (r"error|RMS|p95|\bmax\b|metric|false alarms|delay|time to recover|wrong-exclusion|diverged|CPU|wall time",
     "lowest"),
)
_NUMBER = re.compile(r"^\s*(-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?)(?!\d)")


def figure_rank(stem: str) -> tuple[int, int, str]:
    """Sort key of a study's figure by importance: heat maps, then the headline cases' time series
    (``HEADLINE_CASES`` order), then the study's own summary figures, then the nominal case, then the rest."""
    if stem.startswith("heatmap"):
        return (0, 0, stem)
    for i, case in enumerate(HEADLINE_CASES):
        if stem == f"error_{case}":
            return (1, i, stem)
    if not stem.startswith("error_"):
        return (2, 0, stem)
    return (3, 0, stem) if stem == "error_nominal" else (4, 0, stem)


def best_rule(title: str) -> str | None:
    """"highest", "lowest", "closest to 1" or None (no best cell) for a table of this title (``BEST_RULES``)."""
    for pattern, rule in BEST_RULES:
        if re.search(pattern, title, flags=re.I):
            return rule
    return None


def _value(cell: str) -> float | None:
    m = _NUMBER.match(cell.replace("**", ""))
    return float(m.group(1)) if m else None


def mark_best(md: str) -> str:
    """Bold the best cell of each row of every Markdown table (first column: the row label), by the rule of the
    table's heading (:func:`best_rule`), stated in a line above the table; cells on one line (no ``<br>``)."""
    lines = md.split("\n")
    out: list[str] = []
    title = ""
    i = 0
    while i < len(lines):
        ln = lines[i]
        if re.match(r"^#{1,6} ", ln):
            title = ln.lstrip("#").strip()
        if not ln.startswith("|"):
            out.append(ln)
            i += 1
            continue
        block = []
        while i < len(lines) and lines[i].startswith("|"):
            block.append(lines[i].replace("<br>", " ").replace("<br/>", " "))
            i += 1
        rule = best_rule(title)
        if rule is not None and len(block) > 2:
            out.append(f"*Bold: the best cell of each row ({rule} is best; ties at the printed precision all bold).*")
            out.append("")
            for k in range(2, len(block)):
                cells = block[k].strip().strip("|").split("|")
                vals = [_value(c) for c in cells]
                idx = [j for j in range(1, len(cells)) if vals[j] is not None]
                if len(idx) < 2:
                    continue
                key = {"highest": lambda v: -v, "lowest": lambda v: v, "closest to 1": lambda v: abs(v - 1.0)}[rule]
                best = min(key(vals[j]) for j in idx)
                for j in idx:
                    c = cells[j].strip()
                    if key(vals[j]) == best and not c.startswith("**"):
                        cells[j] = f" **{c}** "
                block[k] = "|" + "|".join(cells) + "|"
        out += block
    return "\n".join(out)


def _slug(text: str, seen: dict[str, int]) -> str:
    """GitHub's heading anchor: lower case, punctuation dropped, spaces to hyphens; repeats get ``-1``, ``-2``."""
    plain = re.sub(r"[`*]", "", text).strip().lower()
    base = re.sub(r"[^\w\- ]", "", plain).replace(" ", "-")
    n = seen.get(base, 0)
    seen[base] = n + 1
    return base if n == 0 else f"{base}-{n}"


def headings(md: str) -> list[tuple[int, str, str]]:
    """(level, text, anchor) of every heading outside code blocks, anchors as :func:`_slug` makes them."""
    seen: dict[str, int] = {}
    out = []
    fence = False
    for ln in md.split("\n"):
        if ln.startswith("```"):
            fence = not fence
            continue
        m = re.match(r"^(#{1,6}) (.*)", ln)
        if m and not fence:
            out.append((len(m.group(1)), m.group(2).strip(), _slug(m.group(2), seen)))
    return out


def table_of_contents(md: str, max_level: int = 4) -> str:
    """A nested Markdown list linking every heading of level 2 to ``max_level`` (the document's title excluded)."""
    items = []
    for level, text, anchor in headings(md):
        if 2 <= level <= max_level:
            items.append("  " * (level - 2) + f"- [{re.sub(r'[`*]', '', text)}](#{anchor})")
    return "\n".join(items)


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
    """Write ``out/report.md`` and ``out/report.html``; return the Markdown path.

    Layout: title and scenario line, a table of contents, one section per study (its tables with the best cell
    of each row in bold, then up to ``MAX_FIGURES`` figures by importance, :func:`figure_rank`), the scenario as
    TOML.
    """
    from studies._common import versions_line
    from testbed.scenario import Scenario, dumps

    out.mkdir(parents=True, exist_ok=True)
    sc = Scenario()
    head = ["# Attitude-estimation and FDIR testbed: study report", "",
            f"Scenario: the thesis preset (`testbed.scenario.Scenario()`), content hash `{sc.content_hash()}` "
            "(TOML at the end); each study's header states its run length, start and seeds. Evaluation seeds "
            "count from 0, FDIR training seeds from 10,000 (disjoint). Cells: median [interquartile range] over "
            "seeds; in each table the best cell of a row is bold, by the rule stated above it.", "",
            f"Report built with: {versions_line()}.", ""]
    parts: list[str] = []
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
        parts.append(mark_best(text))
        pngs = sorted((d / "figures").glob("*.png"), key=lambda p: figure_rank(p.stem)) \
            if (d / "figures").exists() else []
        if pngs:
            parts += [f"### Figures of `{name}`", ""]
        for p in pngs[:MAX_FIGURES]:
            rel = os.path.relpath(p, out)
            parts.append(f"![{name}: {p.stem}]({rel})")
            parts.append("")
            figs.append((rel, p))
        if len(pngs) > MAX_FIGURES:
            rest = ", ".join(f"`{p.name}`" for p in pngs[MAX_FIGURES:])
            parts.append(f"{len(pngs) - MAX_FIGURES} more figures in `{d / 'figures'}`: {rest}.")
        parts.append("")
    parts += ["## Scenario (TOML)", "", "```toml", dumps(sc).strip(), "```", ""]
    body = "\n".join(parts)
    md = "\n".join(head) + "\n## Contents\n\n" + table_of_contents(body) + "\n\n" + body + "\n"
    md_path = out / "report.md"
    md_path.write_text(md)
    (out / "report.html").write_text(to_html(md, dict(figs)))
    if not found:
        print(f"report: no study results under {root}", file=sys.stderr)
    return md_path


def _inline(text: str) -> str:
    t = html.escape(text, quote=False)
    t = re.sub(r"`([^`]+)`", r"<code>\1</code>", t)
    t = re.sub(r"\[([^\]]+)\]\((#[^)]+)\)", r"<a href='\2'>\1</a>", t)
    t = re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", t)
    return re.sub(r"(?<!\w)\*([^*]+)\*(?!\w)", r"<i>\1</i>", t)


def to_html(md: str, images: dict[str, Path]) -> str:
    """A minimal Markdown → HTML conversion (headers, tables, code blocks, images, paragraphs), self-contained."""
    out = ["<!DOCTYPE html><html><head><meta charset='utf-8'><title>Study report</title><style>"
           "body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}table{border-collapse:collapse;"
           "font-size:12px;margin:0.5em 0}td,th{border:1px solid #ccc;padding:2px 6px;white-space:nowrap}"
           "td:first-child{text-align:left}td{text-align:right}.tbl{overflow-x:auto}img{max-width:100%}"
           "ul{margin:0.2em 0}li{margin:0}"
           "pre{background:#f4f4f4;padding:0.5em;overflow:auto;font-size:11px}</style></head><body>"]
    lines = md.splitlines()
    anchors = iter(h[2] for h in headings(md))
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
            out.append(f"<h{n} id='{next(anchors)}'>{_inline(m.group(2))}</h{n}>")
        elif ln.startswith("|"):
            rows = []
            while i < len(lines) and lines[i].startswith("|"):
                rows.append(lines[i])
                i += 1
            cells = [[c.strip() for c in r.strip().strip("|").split("|")] for r in rows]
            body = [r for k, r in enumerate(cells) if not (k == 1 and all(set(c) <= set("-:") for c in r))]
            out.append("<div class='tbl'><table>")
            for k, r in enumerate(body):
                tag = "th" if k == 0 else "td"
                out.append("<tr>" + "".join(f"<{tag}>{_inline(c)}</{tag}>" for c in r) + "</tr>")
            out.append("</table></div>")
            continue
        elif (m := re.match(r"^!\[([^\]]*)\]\(([^)]+)\)", ln)):
            p = images.get(m.group(2))
            if p is not None and p.exists():
                data = base64.b64encode(p.read_bytes()).decode()
                out.append(f"<p><img alt='{html.escape(m.group(1))}' src='data:image/png;base64,{data}'></p>")
        elif re.match(r"^\s*- ", ln):
            out.append("<ul>")
            while i < len(lines) and re.match(r"^\s*- ", lines[i]):
                depth = (len(lines[i]) - len(lines[i].lstrip())) // 2
                out.append(f"<li style='margin-left:{1.5 * depth:g}em'>{_inline(lines[i].strip()[2:])}</li>")
                i += 1
            out.append("</ul>")
            continue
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
