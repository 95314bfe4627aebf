"""The inspection report: ``report.json`` (versioned schema) and a self-contained ``report.html``.

``report.json``::

    {"schema_version": "1.0", "generator": "wing_inspection <version>", "created_utc": ...,
     "aircraft_id": ..., "frame": "aircraft", "units": {"center_m": "m", "depth_mm": "mm", ...},
     "findings": [{"part", "center_m": [x, y, z], "depth_mm", "area_mm2", "extent_mm", "confidence",
                   "kind"}, ...],
     "sections": {"calibration": {...}, "features": {...}, "poses": {...}, "segmentation": {...},
                  "dense": {...}, "mesh": {...}, "alignment": {...}, "deviation": {...}},
     "figures": {"<section>": [{"caption", "file"}]}, "errors": [{"stage", "message"}]}

``depth_mm`` is signed: negative into the skin (dent), positive out of it (bump); ``kind`` is ``dent``,
``bump`` or ``paint`` (colour only). Findings may carry more keys: ``measured_share`` (0..1, the share of the
region that stereo measured; the rest rests on hole fills of textureless skin, and ``confidence`` is scaled by
it) and ``vertices`` (mesh vertices in the region). The HTML embeds every figure as a data URI, so the one file can be
mailed or archived; the PNGs are also kept in ``figures/``.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SCHEMA_VERSION = "1.1"   # 1.1: the detectability section
SCHEMA_PATH = Path(__file__).resolve().parents[1] / "schema" / "report.schema.json"
SECTION_TITLES = {
    "calibration": "Module 1 — camera calibration (paper Fig. 10)",
    "features": "Module 2 — features and matching (paper Table 1, Fig. 13)",
    "poses": "Module 3 — camera poses and sparse cloud (paper Fig. 14)",
    "segmentation": "Module 4 — part segmentation (paper Fig. 15)",
    "dense": "Module 5 — dense cloud with and without masks (paper Fig. 17)",
    "mesh": "Module 6 — Poisson mesh",
    "alignment": "Alignment to the reference",
    "deviation": "Deviation from the reference",
    "detectability": "Detectability — the shallowest dent each patch of skin could have shown",
}
FINDING_KEYS = ("part", "center_m", "depth_mm", "area_mm2", "extent_mm", "confidence", "kind")


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if np.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, Path):
        return str(x)
    return x


@dataclass
class Report:
    """Collects sections, figures, findings and errors; :meth:`write` produces the two files."""

    aircraft_id: str = "aircraft"
    sections: dict[str, dict] = field(default_factory=dict)
    figures: dict[str, list[tuple[str, Any]]] = field(default_factory=dict)
    findings: list[dict] = field(default_factory=list)
    errors: list[dict] = field(default_factory=list)

    def add_section(self, name: str, data: dict) -> None:
        self.sections.setdefault(name, {}).update(data)

    def add_figure(self, section: str, caption: str, image: Any) -> None:
        """``image``: a PNG path or an RGB uint8 array."""
        if isinstance(image, (str, Path)) and not Path(image).is_file():
            self.add_error(section, f"figure {image} is missing")
            return
        self.figures.setdefault(section, []).append((caption, image))

    def add_error(self, stage: str, message: str) -> None:
        self.errors.append({"stage": stage, "message": str(message)})

    def to_json(self, figure_files: dict[str, list[dict]] | None = None) -> dict:
        findings = []
        for f in self.findings:
            missing = [k for k in FINDING_KEYS if k not in f]
            if missing:
                raise ValueError(f"finding {f} lacks {', '.join(missing)}")
            findings.append({k: f[k] for k in FINDING_KEYS} | {k: v for k, v in f.items() if k not in FINDING_KEYS})
        from wing_inspection import __version__

        return _jsonable({
            "schema_version": SCHEMA_VERSION, "generator": f"wing_inspection {__version__}",
            "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "aircraft_id": self.aircraft_id, "frame": "aircraft",
            "units": {"center_m": "m", "depth_mm": "mm (negative: into the skin)", "area_mm2": "mm^2",
                      "extent_mm": "mm", "confidence": "0..1"},
            "findings": findings, "sections": self.sections, "figures": figure_files or {}, "errors": self.errors})

    def write(self, out_dir: str | Path) -> dict[str, Path]:
        import cv2

        out = Path(out_dir)
        (out / "figures").mkdir(parents=True, exist_ok=True)
        files: dict[str, list[dict]] = {}
        blobs: dict[str, list[tuple[str, bytes]]] = {}
        for section, items in self.figures.items():
            for k, (caption, image) in enumerate(items):
                name = f"{section}_{k:02d}.png"
                if isinstance(image, (str, Path)):
                    data = Path(image).read_bytes()
                    if Path(image).suffix.lower() not in (".png",):
                        arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                        data = cv2.imencode(".png", arr)[1].tobytes()
                else:
                    data = cv2.imencode(".png", cv2.cvtColor(np.asarray(image, np.uint8), cv2.COLOR_RGB2BGR))[1].tobytes()
                (out / "figures" / name).write_bytes(data)
                files.setdefault(section, []).append({"caption": caption, "file": f"figures/{name}"})
                blobs.setdefault(section, []).append((caption, data))
        doc = self.to_json(files)
        from wing_inspection.core.upstream import written_whole

        # whole files: the inspection node rewrites them on every report while a browser or fleet client reads
        with written_whole(out / "report.json") as tmp:
            tmp.write_text(json.dumps(doc, indent=2))
        with written_whole(out / "report.html") as tmp:
            tmp.write_text(_html(doc, blobs))
        return {"json": out / "report.json", "html": out / "report.html", "figures": out / "figures"}


def _table(rows: list[dict], keys: list[str]) -> str:
    head = "".join(f"<th>{html.escape(k)}</th>" for k in keys)
    body = ""
    for r in rows:
        cells = []
        for k in keys:
            v = r.get(k, "")
            if isinstance(v, float):
                v = f"{v:.3f}"
            elif isinstance(v, list):
                v = ", ".join(f"{x:.4f}" if isinstance(x, float) else str(x) for x in v)
            cells.append(f"<td>{html.escape(str(v))}</td>")
        body += "<tr>" + "".join(cells) + "</tr>"
    return f"<table><tr>{head}</tr>{body}</table>"


def _kv(data: dict, depth: int = 0) -> str:
    rows = ""
    for k, v in data.items():
        if isinstance(v, dict) and depth < 1:
            val = _kv(v, depth + 1)
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            val = _table(v, list(v[0]))
        elif isinstance(v, float):
            val = f"{v:.4g}"
        else:
            val = html.escape(json.dumps(v) if isinstance(v, (dict, list)) else str(v))
            if len(val) > 300:
                val = val[:300] + "…"
        rows += f"<tr><th>{html.escape(str(k))}</th><td>{val}</td></tr>"
    return f"<table class='kv'>{rows}</table>"


def _detectability_html(data: dict) -> str:
    """The map's per-part summary as one table (the cells stay in report.json)."""
    rows = []
    for part, entry in data.get("parts", {}).items():
        for key, v in entry.items():
            if not key.startswith("r") or not isinstance(v, dict):
                continue
            rows.append({"part": part, "dent radius": key[1:], "area m2": entry.get("area_m2"),
                         **{k.replace("le_", "<= ").replace("_", " "): v[k] for k in v}})
    head = {k: v for k, v in data.items() if k not in ("parts", "cells")}
    head["cells"] = f"{len(data.get('cells', []))} (in report.json: per cell its centre, assessed share, noise, depths)"
    return _kv(head) + (_table(rows, list(rows[0])) if rows else "")


def _html(doc: dict, blobs: dict[str, list[tuple[str, bytes]]]) -> str:
    css = ("body{font-family:sans-serif;margin:24px;color:#222;max-width:1400px}h1{margin-bottom:0}"
           "table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px;"
           "text-align:left}th{background:#f0f0f0}.fig{display:inline-block;margin:6px;vertical-align:top;"
           "max-width:660px}.fig img{max-width:640px;border:1px solid #ddd}.fig p{font-size:12px;margin:2px}"
           ".err{background:#fee;border:1px solid #c33;padding:8px;margin:8px 0}.kv th{width:220px}")
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>Inspection report — "
             f"{html.escape(doc['aircraft_id'])}</title><style>{css}</style></head><body>",
             f"<h1>Inspection report — {html.escape(doc['aircraft_id'])}</h1>",
             f"<p>{html.escape(doc['generator'])}, {html.escape(doc['created_utc'])}; schema "
             f"{doc['schema_version']}; frame: aircraft (metres), depths in mm, negative into the skin.</p>"]
    for e in doc["errors"]:
        parts.append(f"<div class='err'><b>{html.escape(e['stage'])}:</b> {html.escape(e['message'])}</div>")
    parts.append(f"<h2>Findings ({len(doc['findings'])})</h2>")
    if doc["findings"]:
        rows = [dict(f, index=i + 1) for i, f in enumerate(doc["findings"])]
        parts.append(_table(rows, ["index", *FINDING_KEYS]))
    else:
        parts.append("<p>No finding beyond the tolerance.</p>")
    n_long = len(doc["sections"].get("elongated deviations", {}).get("regions", []))
    if n_long:
        parts.append(f"<p>{n_long} elongated deviation(s) beyond the tolerance are not counted as findings: see "
                     "'elongated deviations' below.</p>")
    order = list(SECTION_TITLES) + [s for s in doc["sections"] if s not in SECTION_TITLES]
    for name in order:
        data = doc["sections"].get(name)
        figs = blobs.get(name, [])
        if data is None and not figs:
            continue
        parts.append(f"<h2>{html.escape(SECTION_TITLES.get(name, name))}</h2>")
        if data:
            parts.append(_detectability_html(data) if name == "detectability" else _kv(data))
        for caption, png in figs:
            b64 = base64.b64encode(png).decode("ascii")
            parts.append(f"<div class='fig'><img src='data:image/png;base64,{b64}' alt='{html.escape(caption)}'>"
                         f"<p>{html.escape(caption)}</p></div>")
    parts.append("</body></html>")
    return "\n".join(parts)
