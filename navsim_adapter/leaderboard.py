"""A local leaderboard: entries in SQLite, rendered as Markdown or a static HTML page.

Each entry stores the name, metric version (``v1.1`` / ``v2``), split, date, the run's config
(JSON) and the per-metric means of a results CSV (the ``average`` row NAVSIM writes).

Examples:
    >>> import tempfile, pathlib
    >>> db = Leaderboard(pathlib.Path(tempfile.mkdtemp()) / "lb.sqlite")
    >>> _ = db.add("cv", "v1.1", "navtest", {"score": 0.2, "no_at_fault_collisions": 0.7}, num_scenes=10)
    >>> _ = db.add("mlp", "v1.1", "navtest", {"score": 0.6, "no_at_fault_collisions": 0.9}, num_scenes=10)
    >>> [e["name"] for e in db.entries("v1.1")]
    ['mlp', 'cv']
"""

from __future__ import annotations

import csv
import datetime as dt
import html
import json
import sqlite3
from collections.abc import Mapping
from pathlib import Path

from navsim_adapter.pdms import V1_COLUMNS, V2_COLUMNS

__all__ = ["Leaderboard", "LeaderboardError", "read_average_row"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS entries (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL,
    metric_version TEXT NOT NULL,
    split TEXT NOT NULL,
    date TEXT NOT NULL,
    num_scenes INTEGER NOT NULL,
    config TEXT NOT NULL,
    metrics TEXT NOT NULL
)
"""


class LeaderboardError(ValueError):
    """A bad leaderboard file, version or results CSV."""


def read_average_row(path: str | Path) -> tuple[dict[str, float], int, str]:
    """``(means, num_scenes, version)`` from a results CSV written by ``bevad score``/NAVSIM."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"results CSV not found: {path}")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    avg = [r for r in rows if r.get("token") == "average"]
    if not avg:
        raise LeaderboardError(
            f"{path}: no 'average' row; is this a bevad score / NAVSIM results CSV?"
        )
    cols = [c for c in avg[0] if c not in ("token", "valid")]
    version = "v2" if "traffic_light_compliance" in cols else "v1.1"
    return {c: float(avg[0][c]) for c in cols}, len(rows) - 1, version


class Leaderboard:
    """Entries in one SQLite file (created on first use)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            with self._connect() as con:
                con.execute(_SCHEMA)
        except sqlite3.DatabaseError as err:
            raise LeaderboardError(f"{self.path} is not a leaderboard SQLite file ({err})") from err

    def _connect(self) -> sqlite3.Connection:
        return sqlite3.connect(self.path)

    def add(
        self,
        name: str,
        metric_version: str,
        split: str,
        metrics: Mapping[str, float],
        *,
        num_scenes: int,
        config: Mapping | None = None,
        date: str | None = None,
    ) -> int:
        """Insert an entry; returns its id."""
        if metric_version not in ("v1.1", "v2"):
            raise LeaderboardError(f"metric_version {metric_version!r}: use 'v1.1' or 'v2'")
        if "score" not in metrics:
            raise LeaderboardError("metrics need a 'score' (the mean per-scene PDMS/EPDMS)")
        date = date or dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M")
        with self._connect() as con:
            cur = con.execute(
                "INSERT INTO entries (name, metric_version, split, date, num_scenes, config, metrics) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                (
                    name,
                    metric_version,
                    split,
                    date,
                    int(num_scenes),
                    json.dumps(dict(config or {})),
                    json.dumps(dict(metrics)),
                ),
            )
            return int(cur.lastrowid)

    def entries(self, metric_version: str | None = None, split: str | None = None) -> list[dict]:
        """Entries, best score first."""
        query, args = (
            "SELECT id, name, metric_version, split, date, num_scenes, config, metrics FROM entries",
            [],
        )
        where = []
        if metric_version:
            where.append("metric_version = ?")
            args.append(metric_version)
        if split:
            where.append("split = ?")
            args.append(split)
        if where:
            query += " WHERE " + " AND ".join(where)
        with self._connect() as con:
            rows = con.execute(query, args).fetchall()
        out = [
            {
                "id": r[0],
                "name": r[1],
                "metric_version": r[2],
                "split": r[3],
                "date": r[4],
                "num_scenes": r[5],
                "config": json.loads(r[6]),
                "metrics": json.loads(r[7]),
            }
            for r in rows
        ]
        return sorted(out, key=lambda e: -e["metrics"].get("score", float("-inf")))

    def _table(
        self, metric_version: str | None, split: str | None
    ) -> tuple[list[str], list[list[str]]]:
        entries = self.entries(metric_version, split)
        cols = list(V2_COLUMNS if metric_version == "v2" else V1_COLUMNS)
        header = ["#", "name", "version", "split", "scenes", "date", *cols]
        body = [
            [
                str(i + 1),
                e["name"],
                e["metric_version"],
                e["split"],
                str(e["num_scenes"]),
                e["date"],
            ]
            + [f"{100 * e['metrics'][c]:.2f}" if c in e["metrics"] else "" for c in cols]
            for i, e in enumerate(entries)
        ]
        return header, body

    def to_markdown(self, metric_version: str | None = "v1.1", split: str | None = None) -> str:
        header, body = self._table(metric_version, split)
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(row) + " |" for row in body]
        return "\n".join(lines) + "\n"

    def to_html(
        self,
        metric_version: str | None = "v1.1",
        split: str | None = None,
        title: str = "bevad leaderboard",
    ) -> str:
        header, body = self._table(metric_version, split)
        th = "".join(f"<th>{html.escape(h)}</th>" for h in header)
        trs = "\n".join(
            "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in body
        )
        return (
            "<!DOCTYPE html>\n<html><head><meta charset='utf-8'>"
            f"<title>{html.escape(title)}</title><style>"
            "body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
            "td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}"
            "th{background:#eee}</style></head><body>"
            f"<h1>{html.escape(title)}</h1><p>Metric {html.escape(str(metric_version))}; scores in %.</p>"
            f"<table><thead><tr>{th}</tr></thead><tbody>\n{trs}\n</tbody></table></body></html>\n"
        )
