"""The group level of ``brainmesh bids``: one table of the cohort, robust outlier flags, a report.

Reads only what the participant level wrote (``<prefix>_status.json`` and
``<prefix>_biometrics.tsv`` of each participant) and writes ``OUTPUT_DIR/group/``:

- ``group.tsv``: one row per participant (participant_id, session when the dataset has
  sessions, status ok / failed, reason, outlier, outlier_measures, then the main biometrics:
  every volume and every surface area with a literature range, named
  ``<structure>_<quantity>_<unit>``), with ``group.json`` describing the columns;
- ``report.html``: the table, a thumbnail row per participant linking its report, and each
  biometric's distribution over the cohort against its literature range (static, inline SVG).

A value is an outlier when it lies more than :data:`OUTLIER_Z` robust standard deviations from
the cohort's median: 1.4826 x the median absolute deviation (MAD), or, where the MAD is 0,
1.2533 x the mean absolute deviation; with fewer than :data:`MIN_COHORT` participants
succeeded nothing is flagged.
"""

import html
import json
import math
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from BrainMeshLib import __version__
from BrainMeshLib.core.atomic import write_text
from BrainMeshLib.core.run_paths import RunPaths
from BrainMeshLib.io.tables import read_table_tsv
from BrainMeshLib.workflow.bids_layout import DerivativeNames, Participant
from BrainMeshLib.workflow.lock import is_stale, read_owner

OUTLIER_Z = 3.0
MIN_COHORT = 3
#: the report's thumbnails, from each participant's report pictures
THUMBNAILS = ("render_head.png", "render_cutaway.png", "slices_axial.png")


def robust_z(values: Sequence[float]) -> List[float]:
    """(x - median) / robust sigma of each value (0 where the spread is 0; nan stays nan)."""
    xs = sorted(v for v in values if not math.isnan(v))
    if not xs:
        return [math.nan for _ in values]
    med = _median(xs)
    mad = _median([abs(v - med) for v in xs])
    sigma = 1.4826 * mad if mad > 0 else 1.2533 * sum(abs(v - med) for v in xs) / len(xs)
    return [math.nan if math.isnan(v) else ((v - med) / sigma if sigma > 0 else 0.0) for v in values]


def _median(xs: List[float]) -> float:
    xs = sorted(xs)
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def _float(text) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def main_biometrics(rows: List[dict]) -> Dict[str, dict]:
    """column name -> {"value", "unit", "low", "high"} of a biometrics table's main rows."""
    out = {}
    for r in rows:
        ref = r.get("reference_low") not in (None, "") and r.get("reference_high") not in (None, "")
        if r["quantity"] == "volume" or (r["quantity"] == "surface_area" and ref):
            out[f"{r['structure']}_{r['quantity']}_{r['unit']}"] = {
                "value": _float(r["value"]), "unit": r["unit"],
                "low": _float(r.get("reference_low")), "high": _float(r.get("reference_high"))}
    return out


def _status_of(names: DerivativeNames) -> dict:
    """The participant's status record, with an unfinished or absent run as a failure."""
    try:
        status = json.loads(names.status.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return {"status": "failed", "reason": "no participant-level output"}
    except (OSError, ValueError) as exc:
        return {"status": "failed", "reason": f"unreadable status record: {exc}"}
    if status.get("status") == "running":
        lock = RunPaths(names.run_dir).lock
        owner = read_owner(lock)
        still = owner and not is_stale(lock, owner)
        status = dict(status, status="failed", reason="still running" if still else
                      f"interrupted (the run of pid {status.get('pid')} on {status.get('host')} did not finish)")
    return status


def collect(output_dir: Path, participants: List[Participant]) -> Tuple[List[dict], Dict[str, dict]]:
    """(rows of the group table, column -> {"unit", "low", "high"}) for *participants*."""
    rows, columns = [], {}
    for p in participants:
        names = DerivativeNames(output_dir, p.label, p.session)
        status = _status_of(names)
        ok = status.get("status") == "ok"
        row = {"participant_id": f"sub-{p.label}", "session": p.session or "", "status": "ok" if ok else "failed",
               "reason": "" if ok else (status.get("reason") or "unknown"), "outlier": "", "outlier_measures": "",
               "_names": names, "_values": {}}
        if ok and names.biometrics.is_file():
            for col, b in main_biometrics(read_table_tsv(names.biometrics).rows()).items():
                row["_values"][col] = b["value"]
                columns.setdefault(col, {"unit": b["unit"], "low": b["low"], "high": b["high"]})
        rows.append(row)
    ok_rows = [r for r in rows if r["status"] == "ok"]
    flagged = {id(r): [] for r in ok_rows}
    if len(ok_rows) >= MIN_COHORT:
        for col in columns:
            zs = robust_z([r["_values"].get(col, math.nan) for r in ok_rows])
            for r, z in zip(ok_rows, zs):
                r.setdefault("_z", {})[col] = z
                if not math.isnan(z) and abs(z) > OUTLIER_Z:
                    flagged[id(r)].append((col, z))
    for r in ok_rows:
        r["outlier"] = ("yes" if flagged[id(r)] else "no") if len(ok_rows) >= MIN_COHORT else ""
        r["outlier_measures"] = "; ".join(f"{col} (z={z:+.1f})" for col, z in flagged[id(r)])
        r["_flagged"] = {col for col, _ in flagged[id(r)]}
    return rows, columns


def _header(rows: List[dict], columns: Dict[str, dict]) -> List[str]:
    sessions = any(r["session"] for r in rows)
    return (["participant_id"] + (["session"] if sessions else []) + ["status", "reason", "outlier", "outlier_measures"]
            + list(columns))


def _cell(row: dict, col: str, columns: Dict[str, dict]) -> str:
    """A table cell: a biometric with 6 significant digits (n/a when absent), else the text."""
    if col in columns:
        v = row.get("_values", {}).get(col, math.nan)
        return "n/a" if math.isnan(v) else f"{v:.6g}"
    return str(row.get(col, "")).replace("\t", " ").replace("\n", " ")


def table_text(rows: List[dict], columns: Dict[str, dict]) -> str:
    header = _header(rows, columns)
    lines = ["\t".join(header)] + ["\t".join(_cell(r, c, columns) for c in header) for r in rows]
    return "\n".join(lines) + "\n"


def sidecar(columns: Dict[str, dict]) -> dict:
    """group.json: what each column of group.tsv holds (BIDS tabular-file sidecar)."""
    out = {"participant_id": {"Description": "BIDS participant label"},
           "session": {"Description": "BIDS session label (when the dataset has sessions)"},
           "status": {"Description": "participant-level result", "Levels": {"ok": "all outputs written",
                                                                              "failed": "see reason"}},
           "reason": {"Description": "why the participant failed (one line)"},
           "outlier": {"Description": f"a main biometric beyond {OUTLIER_Z:g} robust standard deviations "
                                      "(1.4826 x MAD) of the cohort's median"},
           "outlier_measures": {"Description": "the biometrics flagged, with their robust z"}}
    for col, c in columns.items():
        ref = "" if math.isnan(c["low"]) else f"; literature range {c['low']:g}-{c['high']:g}"
        out[col] = {"Description": col.replace("_", " ") + ref, "Units": c["unit"]}
    return out


# ---------------------------------------------------------------- report

def _strip_svg(col: str, c: dict, rows: List[dict]) -> str:
    """One biometric over the cohort: a dot per participant over its literature range."""
    pts = [(r["participant_id"] + (f" ses-{r['session']}" if r["session"] else ""), r["_values"][col],
            col in r.get("_flagged", ())) for r in rows if not math.isnan(r["_values"].get(col, math.nan))]
    if not pts:
        return ""
    lo = min([v for _, v, _ in pts] + ([] if math.isnan(c["low"]) else [c["low"]]))
    hi = max([v for _, v, _ in pts] + ([] if math.isnan(c["high"]) else [c["high"]]))
    pad = (hi - lo) * 0.05 or abs(hi) * 0.05 or 1.0
    lo, hi = lo - pad, hi + pad
    w, h, m = 420, 46, 10

    def x(v):
        return m + (w - 2 * m) * (v - lo) / (hi - lo)
    parts = [f"<svg width='{w}' height='{h}' viewBox='0 0 {w} {h}' role='img'>",
             f"<line x1='{m}' y1='26' x2='{w - m}' y2='26' stroke='#999'/>"]
    if not math.isnan(c["low"]):
        parts.append(f"<rect x='{x(c['low']):.1f}' y='14' width='{x(c['high']) - x(c['low']):.1f}' height='24' "
                     f"fill='#cfe8cf'><title>literature {c['low']:g}-{c['high']:g} {c['unit']}</title></rect>")
    for name, v, out in pts:
        parts.append(f"<circle cx='{x(v):.1f}' cy='26' r='5' fill='{'#d33' if out else '#246'}' fill-opacity='0.7'>"
                     f"<title>{html.escape(name)}: {v:.4g} {c['unit']}</title></circle>")
    parts.append(f"<text x='{m}' y='10' font-size='10'>{lo:.4g}</text>"
                 f"<text x='{w - m}' y='10' font-size='10' text-anchor='end'>{hi:.4g}</text></svg>")
    return "".join(parts)


def report_html(rows: List[dict], columns: Dict[str, dict], group_dir: Path) -> str:
    def rel(path: Path) -> str:
        return html.escape(Path(_relpath(path, group_dir)).as_posix())
    header = _header(rows, columns)
    n_ok = sum(r["status"] == "ok" for r in rows)
    out = ["<!DOCTYPE html><html><head><meta charset='utf-8'><title>BrainMesh group report</title><style>",
           "body{font-family:sans-serif;margin:1.5em}table{border-collapse:collapse;font-size:12px}"
           "td,th{border:1px solid #ccc;padding:2px 5px}tr.failed td{background:#fde}td.out{background:#fbb}"
           "img{height:110px;margin:2px}.dist td{border:none}</style></head><body>",
           f"<h1>BrainMesh group report</h1><p>{len(rows)} participants: {n_ok} ok, {len(rows) - n_ok} failed. "
           f"Outliers: beyond {OUTLIER_Z:g} robust SD (1.4826 x MAD) of the cohort median"
           f"{'' if n_ok >= MIN_COHORT else f' (not flagged: fewer than {MIN_COHORT} participants ok)'}. "
           f"BrainMesh {html.escape(__version__)}.</p>", "<h2>Participants</h2><table><tr>"]
    out += [f"<th>{html.escape(c)}</th>" for c in header] + ["</tr>"]
    for r in rows:
        out.append(f"<tr class='{r['status']}'>")
        for c in header:
            text = html.escape(_cell(r, c, columns))
            if c == "participant_id" and r["status"] == "ok" and r["_names"].report.is_file():
                text = f"<a href='{rel(r['_names'].report)}'>{text}</a>"
            cls = " class='out'" if c in r.get("_flagged", ()) else ""
            out.append(f"<td{cls}>{text}</td>")
        out.append("</tr>")
    out.append("</table><h2>Pictures</h2>")
    for r in rows:
        pics = RunPaths(r["_names"].run_dir).report_files
        imgs = [pics / n for n in THUMBNAILS if (pics / n).is_file()] if r["status"] == "ok" else []
        if imgs:
            link = rel(r["_names"].report)
            out.append(f"<p><b>{html.escape(r['_names'].prefix)}</b><br>"
                       + "".join(f"<a href='{link}'><img src='{rel(i)}' alt='{html.escape(i.stem)}'></a>" for i in imgs)
                       + "</p>")
    out.append("<h2>Distributions</h2><p>Dots: participants (red: outlier); green band: literature range "
               "(biometrics.tsv's reference_low-reference_high).</p><table class='dist'>")
    for col, c in columns.items():
        svg = _strip_svg(col, c, [r for r in rows if r["status"] == "ok"])
        if svg:
            out.append(f"<tr><td>{html.escape(col)}</td><td>{svg}</td></tr>")
    out.append("</table></body></html>\n")
    return "".join(out)


def _relpath(path: Path, start: Path) -> str:
    import os
    return os.path.relpath(Path(path).resolve(), Path(start).resolve())


def write_group(output_dir: Path, participants: List[Participant], progress=None) -> Dict[str, Path]:
    """OUTPUT_DIR/group/group.tsv, group.json, report.html; returns them with the rows under "rows"."""
    output_dir = Path(output_dir)
    group = output_dir / "group"
    rows, columns = collect(output_dir, participants)
    paths = {"table": write_text(group / "group.tsv", table_text(rows, columns)),
             "sidecar": write_text(group / "group.json", json.dumps(sidecar(columns), indent=1) + "\n"),
             "report": write_text(group / "report.html", report_html(rows, columns, group))}
    if progress is not None:
        n_ok = sum(r["status"] == "ok" for r in rows)
        progress(1.0, f"group table of {len(rows)} participants ({n_ok} ok) in {group}")
    return dict(paths, rows=[{k: v for k, v in r.items() if not k.startswith("_")} for r in rows])


def participants_with_outputs(output_dir: Path) -> List[Participant]:
    """The participants the participant level wrote into *output_dir* (its status records)."""
    found = []
    for status in sorted(Path(output_dir).glob("sub-*/**/sub-*_status.json")):
        try:
            d = json.loads(status.read_text(encoding="utf-8"))
            found.append(Participant(d["participant_id"][4:], d.get("session")))
        except (OSError, ValueError, KeyError):
            continue
    return found


def merge_participants(expected: List[Participant], written: List[Participant]) -> List[Participant]:
    """*expected* (from BIDS_DIR) and any other participant with outputs, sorted and unique."""
    seen: Dict[Tuple[str, Optional[str]], Participant] = {}
    for p in list(expected) + list(written):
        seen.setdefault((p.label, p.session), p)
    return [seen[k] for k in sorted(seen, key=lambda k: (k[0], k[1] or ""))]
