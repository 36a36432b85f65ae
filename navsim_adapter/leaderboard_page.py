"""The leaderboard as one static HTML page, laid out like NAVSIM's public board.

The score comes first, the sub-scores carry NAVSIM's short names (NC, DAC, DDC, TTC, EP, C; the
long names are tooltips), every score has a small bar, every entry shows its split and scene
count, and a click on a column header sorts the table (a few lines of inline script, no network).
Entries are ranked only against entries on the same split and scene set, one table each. The
page fits a 1200 px window without horizontal scrolling (checked in headless Chromium by
``tests/navsim_adapter/test_leaderboard_page.py`` when Chromium is installed).
"""

from __future__ import annotations

import html
import math

from navsim_adapter.leaderboard_columns import display_columns, scenes_text, short_name

__all__ = ["render_page"]

_STYLE = """
body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;margin:24px auto;max-width:1160px;
     padding:0 12px;color:#1f2328;background:#fff}
h1{font-size:22px;margin:0 0 4px} h2{font-size:16px;margin:28px 0 8px;color:#333}
p.note{color:#57606a;font-size:13px;margin:4px 0 12px}
table{border-collapse:collapse;width:100%;font-size:13px;table-layout:fixed}
col.rank{width:30px} col.metric{width:70px} col.split{width:92px} col.scenes{width:70px}
col.date{width:92px}
th,td{padding:6px 6px;border-bottom:1px solid #e5e7eb;text-align:right;white-space:nowrap;
      overflow:hidden;text-overflow:ellipsis}
th{background:#f6f8fa;font-weight:600;cursor:pointer;user-select:none;position:sticky;top:0}
th[title]{text-decoration:underline dotted #8c959f}
th.sorted-desc::after{content:" \\25BE"} th.sorted-asc::after{content:" \\25B4"}
td.name,th.name{text-align:left;white-space:normal;overflow-wrap:anywhere}
td.score{font-weight:700;font-size:14px}
tr:hover td{background:#f6f8fa}
.cell{display:flex;flex-direction:column;align-items:flex-end;gap:2px}
.bar{height:4px;width:56px;background:#eaeef2;border-radius:2px;overflow:hidden}
.bar>span{display:block;height:100%;background:#3b82f6}
td.score .bar>span{background:#16a34a}
td.rank{color:#57606a;width:24px}
"""

_SCRIPT = """
document.querySelectorAll("table.board").forEach(function (table) {
  table.querySelectorAll("th").forEach(function (th, col) {
    th.addEventListener("click", function () {
      var desc = !th.classList.contains("sorted-desc");
      table.querySelectorAll("th").forEach(function (h) {
        h.classList.remove("sorted-desc", "sorted-asc");
      });
      th.classList.add(desc ? "sorted-desc" : "sorted-asc");
      var body = table.tBodies[0];
      var rows = Array.prototype.slice.call(body.rows);
      rows.sort(function (a, b) {
        var x = a.cells[col].dataset.v, y = b.cells[col].dataset.v;
        var nx = parseFloat(x), ny = parseFloat(y);
        var c = (isNaN(nx) || isNaN(ny)) ? String(x).localeCompare(String(y)) : nx - ny;
        return desc ? -c : c;
      });
      rows.forEach(function (r) { body.appendChild(r); });
    });
  });
});
"""


def _e(text) -> str:
    return html.escape(str(text), quote=True)


def _score_cell(value, css: str) -> str:
    if value is None or math.isnan(value):
        shown = "" if value is None else "n/a"
        return f'<td class="{css}" data-v="-1" title="not defined on these scenes">{shown}</td>'
    pct = 100 * value
    return (
        f'<td class="{css}" data-v="{pct:.4f}"><div class="cell">{pct:.2f}'
        f'<div class="bar"><span style="width:{pct:.1f}%"></span></div></div></td>'
    )


def _table(group: dict, metric_version: str | None) -> str:
    cols = display_columns(metric_version)
    heads = ['<th class="rank" title="rank on this split and scene set">#</th>',
             '<th class="name">name</th>']  # fmt: skip
    for c in cols:
        short, long = short_name(c, metric_version)
        heads.append(f'<th title="{_e(long)} (%)">{_e(short)}</th>')
    heads += ['<th title="the scenes this entry was scored on">split</th>',
              '<th title="number of scenes scored">scenes</th>', "<th>date</th>"]  # fmt: skip
    cols_html = (
        '<colgroup><col class="rank"><col class="name">'
        + '<col class="metric">' * len(cols)
        + '<col class="split"><col class="scenes"><col class="date"></colgroup>'
    )
    rows = []
    for e in group["entries"]:
        cells = [f'<td class="rank" data-v="{e["rank"]}">{e["rank"]}</td>',
                 f'<td class="name" data-v="{_e(e["name"])}">{_e(e["name"])}</td>']  # fmt: skip
        for c in cols:
            cells.append(_score_cell(e["metrics"].get(c), "score" if c == "score" else "sub"))
        cells += [
            f'<td data-v="{_e(e["split"])}" title="{_e(e["split"])}">{_e(e["split"])}</td>',
            f'<td data-v="{e["num_scenes"]}">{e["num_scenes"]}</td>',
            f'<td data-v="{_e(e["date"])}">{_e(str(e["date"])[:10])}</td>',
        ]
        rows.append("<tr>" + "".join(cells) + "</tr>")
    set_note = f" &middot; scene set {_e(group['scene_set'])}" if group["scene_set"] else ""
    return (
        f"<h2>{_e(group['metric_version'])} &middot; split {_e(group['split'])} &middot; "
        f"{scenes_text(group['num_scenes'])}{set_note}</h2>\n"
        f'<table class="board">{cols_html}<thead><tr>{"".join(heads)}</tr></thead>\n<tbody>\n'
        + "\n".join(rows)
        + "\n</tbody></table>"
    )


def render_page(groups: list[dict], metric_version: str | None, title: str) -> str:
    """The whole page for :meth:`Leaderboard.groups` output."""
    name = "EPDMS v2" if metric_version == "v2" else "PDMS v1.1"
    body = "\n".join(_table(g, metric_version) for g in groups) or "<p>No entries yet.</p>"
    return (
        "<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>"
        f"<title>{_e(title)}</title><style>{_STYLE}</style></head><body>\n"
        f"<h1>{_e(title)}</h1>\n"
        f'<p class="note">{name}; scores in %. Entries are ranked only against entries scored '
        "on the same split and scene set. Click a column to sort; hover a column name for its "
        "full name.</p>\n"
        f"{body}\n<script>{_SCRIPT}</script></body></html>\n"
    )
