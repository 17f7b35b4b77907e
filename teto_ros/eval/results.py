"""Evaluation outputs on disk: one JSON + one Markdown table (+ PNGs) per run, and one report page.

:func:`write_result` writes ``DIR/NAME.json`` (``{"teto_eval": 1, "kind", "title", "notes",
"result", "tables", "images"}``) and ``DIR/NAME.md``; :func:`build_report` gathers every
such JSON of a folder into ``DIR/report.md`` or ``DIR/report.html`` (images by relative path).
All files are written atomically.
"""

from __future__ import annotations

import html
import json
import math
import os
from pathlib import Path
from typing import Any

from teto_ros.io.atomic import atomic_file

__all__ = ["ResultsError", "write_result", "build_report", "markdown_table", "load_results"]

MARKER = "teto_eval"


class ResultsError(ValueError):
    """A results folder without results, or an unreadable result file."""


def _fmt(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "n/a"
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


def markdown_table(header: list[str], rows: list[list[Any]]) -> str:
    """A GitHub-flavoured Markdown table (floats to 4 significant digits, NaN as n/a)."""
    out = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    out += ["| " + " | ".join(_fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _json_default(o):
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_result(out_dir: str | os.PathLike, name: str, kind: str, title: str, result: dict,
                 tables: list[dict], images: list[str | os.PathLike] = (),
                 notes: list[str] = ()) -> dict[str, Path]:
    """Write one evaluation's JSON and Markdown.

    Args:
        out_dir: the results folder.
        name: file stem (``NAME.json``, ``NAME.md``).
        kind: ``track``, ``flow``, ``oats``, ``iei``, ``vfi``.
        title: section title.
        result: the numbers (any JSON-able dict).
        tables: ``[{"caption", "header", "rows"}]`` for the Markdown.
        images: PNG paths (inside ``out_dir``).
        notes: lines said under the title (protocol, which mode produced the numbers).

    Returns:
        ``{"json": path, "md": path}``.
    """
    out = Path(out_dir)
    imgs = [Path(p).name for p in images]
    doc = {MARKER: 1, "kind": kind, "title": title, "notes": list(notes), "result": result,
           "tables": tables, "images": imgs}
    jpath, mpath = out / f"{name}.json", out / f"{name}.md"
    text = json.dumps(doc, indent=1, default=_json_default, allow_nan=True)
    with atomic_file(mpath, "w") as f:
        f.write(_section_md(doc, level=1))
    with atomic_file(jpath, "w") as f:  # last: a result JSON means its files are all there
        f.write(text + "\n")
    return {"json": jpath, "md": mpath}


def _section_md(doc: dict, level: int) -> str:
    lines = [f"{'#' * level} {doc['title']}", ""]
    for n in doc.get("notes", []):
        lines += [n, ""]
    for t in doc.get("tables", []):
        if t.get("caption"):
            lines += [f"**{t['caption']}**", ""]
        lines += [markdown_table(t["header"], t["rows"]), ""]
    for img in doc.get("images", []):
        lines += [f"![{img}]({img})", ""]
    return "\n".join(lines)


def load_results(folder: str | os.PathLike) -> list[dict]:
    """Every result JSON of ``folder`` written by :func:`write_result` (sorted by name)."""
    p = Path(folder)
    if not p.is_dir():
        raise FileNotFoundError(f"results folder not found: {p}")
    docs = []
    for f in sorted(p.glob("*.json")):
        try:
            d = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ResultsError(f"{f}: not readable JSON ({exc})") from None
        if isinstance(d, dict) and d.get(MARKER) == 1:
            d["_file"] = f.name
            docs.append(d)
    if not docs:
        raise ResultsError(f"{p}: no teto eval results (*.json from teto eval ...)")
    return docs


def build_report(folder: str | os.PathLike, fmt: str = "md",
                 title: str = "teto evaluation report") -> Path:
    """One page gathering every result of ``folder``: ``report.md`` or ``report.html``.

    Args:
        folder: a folder filled by ``teto eval ... --out``.
        fmt: ``"md"`` or ``"html"``.
        title: page title.

    Returns:
        The page written.
    """
    if fmt not in ("md", "html"):
        raise ResultsError(f"report format must be md or html, got {fmt!r}")
    docs = load_results(folder)
    p = Path(folder)
    missing = [i for d in docs for i in d.get("images", []) if not (p / i).is_file()]
    if missing:
        raise ResultsError(f"{p}: images named by the results are missing: {', '.join(missing)}")
    if fmt == "md":
        body = [f"# {title}", ""]
        body += [f"- [{d['title']}](#{_anchor(d['title'])}) (`{d['_file']}`)" for d in docs]
        body.append("")
        body += [_section_md(d, level=2) for d in docs]
        text = "\n".join(body)
    else:
        text = _html(docs, title)
    out = p / f"report.{fmt}"
    with atomic_file(out, "w") as f:
        f.write(text)
    return out


def _anchor(t: str) -> str:
    """The heading anchor GitHub makes: lower case, punctuation dropped, spaces as '-'."""
    return "".join(c for c in t.lower() if c.isalnum() or c in " -_").replace(" ", "-")


def _html(docs: list[dict], title: str) -> str:
    e = html.escape
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{e(title)}</title>",
             "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}"
             "table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #bbb;"
             "padding:3px 8px;text-align:right}img{max-width:520px;margin:4px}</style>"
             f"</head><body><h1>{e(title)}</h1>"]
    for d in docs:
        parts.append(f"<h2>{e(d['title'])}</h2>")
        parts += [f"<p>{e(n)}</p>" for n in d.get("notes", [])]
        for t in d.get("tables", []):
            if t.get("caption"):
                parts.append(f"<p><b>{e(t['caption'])}</b></p>")
            parts.append("<table><tr>" + "".join(f"<th>{e(str(h))}</th>" for h in t["header"])
                         + "</tr>")
            for r in t["rows"]:
                parts.append("<tr>" + "".join(f"<td>{e(_fmt(c))}</td>" for c in r) + "</tr>")
            parts.append("</table>")
        parts += [f"<img src='{e(i)}' alt='{e(i)}'>" for i in d.get("images", [])]
    parts.append("</body></html>")
    return "\n".join(parts)
