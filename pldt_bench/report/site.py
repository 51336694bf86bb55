"""The static web leaderboard: ``pldt-bench leaderboard [SUITE] --html DIR``.

One self-contained page per suite (``DIR/<suite>/index.html``, its figures as PNG files beside
it) and an index (``DIR/index.html``). No server, no CDN, no web font: the CSS and the few lines
of JavaScript that sort the tables are inline, so the site opens from disk on an offline machine
and GitHub Pages can serve the folder as it is.

What a page holds, all computed from the results store as the Markdown board is:

- the final and best scores, one row per agent, one column per task and their average
  (mean ± std over seeds), every cell carrying its own provenance (seeds, dates, data checksum,
  config hash, code revision) on hover, and the Provenance table to expand;
- the rliable aggregates (IQM / mean / median with 95 % CIs) and the probability of
  improvement of the suite's reference agent, with the reading that never overclaims;
- the numbers other people reported, in their own labelled table, never mixed with ours;
- the budget, the data and the figures.

Every table sorts on a click of its header (numbers by value, missing values last).
"""

from __future__ import annotations

import html
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pldt_bench.catalog.suites import list_suites
from pldt_bench.io import atomic_write_text
from pldt_bench.report import (
    DIRECTION_HEADING,
    REPORTED,
    VARIANT_HEADINGS,
    budget_table,
    notes,
)
from pldt_bench.report.leaderboard import (
    MAIN,
    PLOTS,
    datasets_table,
    environment_lines,
    provenance_table,
)
from pldt_bench.report.plots import draw_figures
from pldt_bench.report.summary import Aggregates, SuiteResults, aggregates, collect
from pldt_bench.report.tables import (
    WHICH,
    aggregates_table,
    average_best,
    average_row,
    direction_table,
    direction_tasks,
    full_seeds,
    improvement_table,
    reported_table,
    reward_timing_controls,
    row_best,
    variant_groups,
    variant_table,
)
from pldt_bench.results import ResultsStore
from pldt_bench.runner.runs import load_suite

_NUMBER = re.compile(r"^\s*\**\s*(-?\d+(?:\.\d+)?)")

CSS = """
body{font:15px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0;color:#1b1f24;
background:#fafbfc}
main{max-width:1320px;margin:0 auto;padding:1.2em 1.5em 3em}
h1{font-size:1.55em;margin:.3em 0}h2{font-size:1.2em;margin:1.6em 0 .5em;border-bottom:1px solid
#d8dee4;padding-bottom:.2em}
p.meta{color:#57606a}.headline{background:#eef4ff;border-left:4px solid #3b6fd8;padding:.6em .9em}
table{border-collapse:collapse;margin:.4em 0 1em;background:#fff;font-size:.92em}
th,td{border:1px solid #d8dee4;padding:.3em .6em;text-align:right;vertical-align:top}
th:first-child,td:first-child,td.t{text-align:left}
.wide{overflow-x:auto}
thead th{background:#f1f3f5;cursor:pointer;user-select:none;white-space:nowrap}
thead th:hover{background:#e2e7ec}
thead th[aria-sort=ascending]::after{content:" \\25B2"}
thead th[aria-sort=descending]::after{content:" \\25BC"}
tfoot td{font-weight:600;background:#f6f8fa}
td.best{font-weight:700}td.stale{background:#fff6e5}td.missing{color:#8c959f}
td[title]{cursor:help}
.reported{border-left:4px solid #bf8700;padding-left:.8em}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #d8dee4;background:#fff}
figcaption{color:#57606a;font-size:.9em}
details summary{cursor:pointer;color:#0b57d0}
nav a{margin-right:1em}code{font-size:.9em}
"""

JS = """
(function () {
  function key(td) {
    if (!td) return null;
    var v = td.getAttribute('data-v');
    if (v === null || v === '') return null;
    var n = Number(v);
    return isNaN(n) ? v.toLowerCase() : n;
  }
  function sortTable(table, col, th) {
    var body = table.tBodies[0];
    var rows = Array.prototype.slice.call(body.rows);
    var desc = th.getAttribute('aria-sort') !== 'descending';
    rows.sort(function (a, b) {
      var x = key(a.cells[col]), y = key(b.cells[col]);
      if (x === null && y === null) return 0;
      if (x === null) return 1;
      if (y === null) return -1;
      if (x < y) return desc ? 1 : -1;
      if (x > y) return desc ? -1 : 1;
      return 0;
    });
    rows.forEach(function (r) { body.appendChild(r); });
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (c) {
      c.removeAttribute('aria-sort');
    });
    th.setAttribute('aria-sort', desc ? 'descending' : 'ascending');
  }
  Array.prototype.forEach.call(document.querySelectorAll('table.sortable'), function (table) {
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (th, i) {
      th.tabIndex = 0;
      th.title = 'sort by this column';
      th.addEventListener('click', function () { sortTable(table, i, th); });
      th.addEventListener('keydown', function (e) {
        if (e.key === 'Enter' || e.key === ' ') { e.preventDefault(); sortTable(table, i, th); }
      });
    });
  });
})();
"""


def _e(x: object) -> str:
    return html.escape(str(x), quote=True)


def _md_inline(text: str) -> str:
    """The little Markdown our tables use (``code``, **bold**) as HTML, escaped."""
    out = _e(text)
    out = re.sub(r"`([^`]+)`", r"<code>\1</code>", out)
    return re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", out)


def _sort_value(text: str) -> str:
    m = _NUMBER.match(text.replace("−", "-"))
    if m:
        return m.group(1)
    return "" if text.strip() in ("—", "", "(incomplete)") else text.strip().strip("*")


def md_table_html(md: str, cls: str = "sortable") -> str:
    """A Markdown table (as :func:`pldt_bench.report.tables.md_table` writes it) as a sortable
    HTML table; a trailing **average** row goes to the footer so sorting leaves it last."""
    lines = [x for x in md.strip().splitlines() if x.startswith("|")]
    if len(lines) < 2:
        return ""
    cells = [[c.strip() for c in x.strip().strip("|").split("|")] for x in lines]
    head, rows = cells[0], cells[2:]
    foot = [r for r in rows if r and r[0].strip("*") == "average"]
    rows = [r for r in rows if r not in foot]

    def td(c: str) -> str:
        v = _sort_value(c)
        text = ' class="t"' if v and not _NUMBER.match(v) else ""
        return f'<td{text} data-v="{_e(v)}">{_md_inline(c)}</td>'

    def tr(r: Sequence[str]) -> str:
        return "<tr>" + "".join(td(c) for c in r) + "</tr>"

    parts = [f'<div class="wide"><table class="{cls}"><thead><tr>'
             + "".join(f"<th>{_md_inline(h)}</th>" for h in head) + "</tr></thead><tbody>"]  # fmt: skip
    parts += [tr(r) for r in rows]
    parts.append("</tbody>")
    if foot:
        parts.append("<tfoot>" + "".join(tr(r) for r in foot) + "</tfoot>")
    parts.append("</table></div>")
    return "".join(parts)


def score_table_html(res: SuiteResults, which: str) -> str:
    """Agents as rows, tasks as columns plus the average: mean ± std over seeds; each cell's
    title is its provenance; bold: each column's best among cells with every seed."""

    best = {t: row_best(res, t, which) for t in res.tasks}
    avg = average_row(res, which)
    avg_best = average_best(res, which)
    head = ["agent", *res.tasks] + (["average"] if len(res.normalised_tasks) > 1 else [])
    out = ['<div class="wide"><table class="sortable scores"><thead><tr>'
           + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr></thead><tbody>"]  # fmt: skip
    for a in res.agents:
        row = [f'<td data-v="{_e(a)}">{_e(a)}</td>']
        for t in res.tasks:
            c = res.cell(a, t)
            st = c.stats(which) if c is not None else None
            if c is None or st is None:
                label = ("(incomplete)" if c is not None and c.curves
                         else "—" if res.in_grid(a, t) else "n/a")  # fmt: skip
                title = f' title="{_e(c.provenance.text())}"' if c is not None and c.curves else ""
                row.append(f'<td class="missing" data-v=""{title}>{label}</td>')
                continue
            m, s = st
            text = f"{m:.1f} ± {s:.1f}" if c.n > 1 else f"{m:.1f}"
            if c.n < c.seeds_asked:
                text += f" ({c.n}/{c.seeds_asked} seeds)"
            why = c.outdated()
            classes = [x for x, on in (("best", a in best[t]), ("stale", bool(why))) if on]
            if why:
                text += " †"
            title = c.provenance.text() + (f"; † {why}" if why else "")
            row.append(f'<td class="{" ".join(classes)}" data-v="{m:.6g}" title="{_e(title)}" '
                       f'tabindex="0">{_e(text)}</td>')  # fmt: skip
        if len(head) > len(res.tasks) + 1:
            if a in avg:
                cls = ' class="best"' if a in avg_best else ""
                partial = "" if full_seeds(res, a) else " (partial)"
                row.append(f'<td{cls} data-v="{avg[a]:.6g}">{avg[a]:.1f}{partial}</td>')
            else:
                row.append('<td class="missing" data-v="">—</td>')
        out.append("<tr>" + "".join(row) + "</tr>")
    out.append("</tbody></table></div>")
    return "".join(out)


def aggregates_html(agg: Aggregates) -> str:

    return md_table_html(aggregates_table(agg))


def _section(title: str, anchor: str, body: str) -> str:
    return f'<section id="{anchor}"><h2>{_e(title)}</h2>{body}</section>'


def render_page(
    res: SuiteResults, agg: Aggregates, figures: Sequence[tuple[str, str]] = (), *,
    results_label: str = "results/", index_link: str | None = "../index.html",
) -> str:  # fmt: skip
    """One suite's page; ``figures`` are (file name beside the page, caption)."""

    s = res.suite
    parts = [f"<h1>{_e(s.description or s.name)}</h1>"]
    if index_link:
        parts.append(f'<nav><a href="{_e(index_link)}">all suites</a></nav>')
    parts.append(
        f'<p class="meta">Suite <code>{_e(s.name)}</code>. Measured {_e(res.measured())}; '
        f"seeds {_e(s.seeds_text())}; {res.n_evals} evaluations in "
        f"{_md_inline(res.stored_in(results_label))}. Scores are normalised (100 × (R − random) "
        "/ (expert − random)) unless marked raw; mean ± std over seeds. Hover a score for its "
        "provenance; click a column header to sort.</p>"
    )
    if agg.improvement and agg.reference is not None:
        lines = [agg.verdict(a) for a in agg.improvement]
        parts.append('<div class="headline"><ul>'
                     + "".join(f"<li>{_e(x)}</li>" for x in lines)
                     + "</ul></div>")  # fmt: skip
    for which in ("final", "best"):
        parts.append(_section(WHICH[which], which, score_table_html(res, which)))
    kind, groups = variant_groups(res)
    if groups:
        title, text = VARIANT_HEADINGS[kind]
        parts.append(_section(title, "variants", f"<p>{_md_inline(text)}</p>" + "".join(
            f"<p><b>{_e(t)}</b></p>" + md_table_html(variant_table(res, cols, reps=agg.reps))
            + (f"<p>{_e(c)}</p>" if (c := reward_timing_controls(res, cols)) else "")
            for t, cols in groups)))  # fmt: skip
    if directed := direction_tasks(res):
        title, text = DIRECTION_HEADING
        parts.append(_section(title, "directions", f"<p>{_e(text)}</p>" + "".join(
            f"<p><b>{_e(t)}</b></p>" + md_table_html(direction_table(res, t))
            for t in directed)))  # fmt: skip
    if agg.intervals:
        parts.append(_section(
            "Aggregate statistics (final evaluation)", "aggregates",
            f"<p>rliable over runs × tasks ({len(agg.tasks)} normalised tasks), 95 % "
            "stratified-bootstrap confidence intervals; IQM = interquartile mean.</p>"
            + aggregates_html(agg)))  # fmt: skip
    if agg.improvement:
        parts.append(_section(f"Probability of improvement of {agg.reference}", "improvement",
                              md_table_html(improvement_table(agg))))  # fmt: skip
    for seed_paper, (title, text) in REPORTED.items():
        reported = reported_table(res, seed_paper)
        if reported is not None:
            table, sources = reported
            parts.append(_section(
                title, "reported-paper" if seed_paper else "reported",
                f'<div class="reported"><p>{_e(text)}</p>' + md_table_html(table) + "<p>"
                + "<br>".join(_e(x) for x in sources) + "</p></div>"))  # fmt: skip
    if figures:
        figs = "".join(f'<figure><img src="{_e(name)}" alt="{_e(cap)}" loading="eager">'
                       f"<figcaption>{_e(cap)}</figcaption></figure>" for name, cap in figures)  # fmt: skip
        parts.append(_section("Figures", "figures", figs))
    parts.append(_section("Budget", "budget", md_table_html(budget_table(res))))
    data_md = datasets_table(res)
    table_md, _, footnote = data_md.partition("\n\n")
    env = "".join(f"<li>{_md_inline(x)}</li>" for x in environment_lines(res))
    parts.append(_section("Data", "data", md_table_html(table_md)
                          + (f"<p>{_md_inline(footnote)}</p>" if footnote else "")
                          + f"<ul>{env}</ul>"))  # fmt: skip
    parts.append(_section(
        "Provenance", "provenance",
        "<details><summary>Seeds, dates, data checksum (†: the card pins other data now), "
        "config hash and code revision of every cell, from its own runs</summary>"
        + md_table_html(provenance_table(res)) + "</details>"))  # fmt: skip
    note = notes(res) + list(s.notes)
    if note:
        parts.append(_section("Notes", "notes", "<ul>" + "".join(f"<li>{_md_inline(n)}</li>"
                                                                 for n in note) + "</ul>"))  # fmt: skip
    return _document(f"pldt-bench: {s.name}", "".join(parts))


def _document(title: str, body: str) -> str:
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f'<link rel="icon" href="data:,"><title>{_e(title)}</title><style>{CSS}</style></head>'
        f'<body><main>{body}<p class="meta">Generated by <code>pldt-bench leaderboard '
        f"--html</code> from the results store; rebuild it rather than edit it.</p></main>"
        f"<script>{JS}</script></body></html>\n"
    )


def write_site(
    store: ResultsStore, out_dir: str | Path, *, suites: Sequence[Any] | None = None,
    reps: int = 2000, results_label: str = "results/", plots: bool = True,
) -> Path:  # fmt: skip
    """Write the site into ``out_dir``: one page per suite (``suites``: Suite objects, names or
    .toml paths; default every shipped suite with stored results) and ``index.html``; returns
    the index's path."""

    out = Path(out_dir)
    if suites is None:
        names = [n for n in store.suites() if n in list_suites()]
        names.sort(key=lambda n: (n != MAIN, n))
        chosen = [load_suite(n) for n in names]
    else:
        chosen = [load_suite(x) if isinstance(x, str | Path) else x for x in suites]
    entries = []
    for suite in chosen:
        res = collect(suite, store, only_stored=suite.name != MAIN and suites is None)
        agg = aggregates(res, reps=reps)
        folder = out / suite.name
        folder.mkdir(parents=True, exist_ok=True)
        figures: list[tuple[str, str]] = []
        if plots:
            drawn = draw_figures(res, agg, folder)
            for stem, caption in PLOTS:
                path = drawn[stem]
                if path is not None:
                    figures.append((path.name, caption))
                else:
                    (folder / f"{stem}.png").unlink(missing_ok=True)
        page = render_page(res, agg, figures, results_label=results_label)
        atomic_write_text(folder / "index.html", page)
        entries.append((suite, res))
    items = "".join(
        f'<li><a href="{_e(s.name)}/index.html">{_e(s.name)}</a>: {_e(s.description)} '
        f'<span class="meta">({r.n_evals} evaluations, measured {_e(r.measured())})</span></li>'
        for s, r in entries
    )
    index = _document("pldt-bench leaderboards",
                      "<h1>pldt-bench leaderboards</h1><p class=\"meta\">One page per suite, "
                      "computed from the results store.</p>" + f"<ul>{items}</ul>")  # fmt: skip
    return atomic_write_text(out / "index.html", index)


__all__ = ["md_table_html", "render_page", "score_table_html", "write_site"]
