"""What a yield engineer reads off one lot: PSNR before/after, yield by ISO class, defect heat maps.

All of it is computed from each serial's newest revision in the lot and its newest finished
correction (the same records :func:`defectfix.service.crud.lot_yields` counts):

- **PSNR histogram**: per corrected panel, the worst retinal PSNR over its cases before
  correction (the defective panel) and after, against the reference of the policy its job was
  decided under; infinite PSNR (identical images) is counted apart as "exact".
- **Yield by ISO class**: per class, panels, ISO passes, passes after correction, failures and
  pending panels.
- **Defect heat map**: every defect of every panel binned by its position on the panel
  (positions scaled to the bin grid, so panels of one geometry line up exactly), one grid per
  defect type. A fault that repeats across panels (a dead driver column, a reticle stitching
  seam) stands out as a line that a random spread of defects does not make.

Images are drawn here (PNG heat maps as data URIs, an inline SVG histogram): the page loads
nothing from anywhere else.
"""

from __future__ import annotations

import base64
import csv
import io
import json
import math
from dataclasses import dataclass, field

import numpy as np

from ..defects import ISO_CLASSES, TYPE_DEAD, TYPE_HOT, TYPE_STUCK, WORSE_THAN_IV

__all__ = ["DEFECT_TYPES", "LotReport", "lot_report", "report_of_lot", "heatmap_counts", "csv_export", "heatmap_png",
           "histogram_svg", "HEATMAP_MAX_BINS"]

DEFECT_TYPES = {"hot": TYPE_HOT, "dead": TYPE_DEAD, "stuck": TYPE_STUCK}
"""Heat map layers: ISO 13406-2 type 1 (hot pixel), 2 (dead pixel), 3 (stuck sub-pixel)."""
HEATMAP_MAX_BINS = 80
"""Default bins across the panel's width (fewer when the panel has fewer columns)."""
_CLASSES = (*ISO_CLASSES, WORSE_THAN_IV)
_PSNR_BIN_DB = 2.0


@dataclass
class LotReport:
    """The figures of one lot (see the module docstring); plain data, JSON-ready by ``to_dict``."""

    lot: str
    panels: int
    by_class: list[dict]
    psnr: dict
    heatmap: dict
    rows: list[dict] = field(repr=False)

    def to_dict(self) -> dict:
        return {"lot": self.lot, "panels": self.panels, "by_class": self.by_class, "psnr": self.psnr,
                "heatmap": {**self.heatmap, "counts": {k: v.tolist() for k, v in self.heatmap["counts"].items()}}}


def _proven_within(job) -> float | None:
    """The decided job's worst proven distance from the optimum's PSNR (dB), or None (no job,
    a job from before certificates, or one without a bound)."""
    certificate = (job.result or {}).get("certificate") if job is not None else None
    return None if certificate is None else certificate.get("worst_within_db")


def _worst(cases, key: str, reference: str) -> float | None:
    """Lowest PSNR over the cases; inf when every case is exact (stored as None)."""
    values = [math.inf if c[key][reference] is None else float(c[key][reference]) for c in cases]
    return min(values) if values else None


def _bins_for(width: int, height: int, bins_x: int | None, bins_y: int | None) -> tuple[int, int]:
    bins_x = bins_x or min(width, HEATMAP_MAX_BINS)
    bins_y = bins_y or max(1, min(height, round(bins_x * height / width)))
    return bins_x, bins_y


def heatmap_counts(maps, bins_x: int, bins_y: int) -> dict[str, np.ndarray]:
    """Defects per bin, summed over maps, per defect type: ``{name: (bins_y, bins_x) int array}``.

    Parameters
    ----------
    maps : iterable of (width, height, entries)
        Each panel's size and its defect entries (dicts with ``x``, ``y``, ``type``, as in the
        ``defectfix-defect-map`` JSON format).
    bins_x, bins_y : int
        A defect at column x of a W-column panel falls in bin ``x * bins_x // W`` (rows alike).
    """
    counts = {name: np.zeros((bins_y, bins_x), np.int64) for name in DEFECT_TYPES}
    for width, height, entries in maps:
        if not entries:
            continue
        x = np.fromiter((e["x"] for e in entries), np.int64, len(entries))
        y = np.fromiter((e["y"] for e in entries), np.int64, len(entries))
        kind = np.fromiter((e["type"] for e in entries), np.int64, len(entries))
        bx, by = x * bins_x // width, y * bins_y // height
        for name, code in DEFECT_TYPES.items():
            chosen = kind == code
            np.add.at(counts[name], (by[chosen], bx[chosen]), 1)
    return counts


def _histogram(before: list[float], after: list[float]) -> dict:
    finite = [v for v in (*before, *after) if math.isfinite(v)]
    if finite:
        low = _PSNR_BIN_DB * math.floor(min(finite) / _PSNR_BIN_DB)
        high = _PSNR_BIN_DB * (math.floor(max(finite) / _PSNR_BIN_DB) + 1)
    else:
        low, high = 0.0, _PSNR_BIN_DB
    edges = np.arange(low, high + _PSNR_BIN_DB / 2, _PSNR_BIN_DB)

    def count(values):
        values = [v for v in values if math.isfinite(v)]
        return np.histogram(values, bins=edges)[0].astype(int).tolist()

    return {"edges_db": [float(e) for e in edges], "before": count(before), "after": count(after),
            "exact_before": sum(math.isinf(v) for v in before), "exact_after": sum(math.isinf(v) for v in after)}


def lot_report(lot: str, panels, jobs: dict, *, bins_x: int | None = None, bins_y: int | None = None) -> LotReport:
    """The lot's figures from its panels (newest revisions) and their jobs.

    Parameters
    ----------
    lot : str
    panels : list of Panel
    jobs : dict
        ``crud.latest_jobs`` of those panels.
    bins_x, bins_y : int, optional
        Heat map grid; default at most :data:`HEATMAP_MAX_BINS` across, with the first panel's
        aspect ratio.
    """
    rows, maps, before, after, thresholds = [], [], [], [], set()
    classes = {name: {"iso_class": name, "panels": 0, "iso_pass": 0, "corrected_pass": 0, "corrected_fail": 0,
                      "pending": 0} for name in _CLASSES}
    for panel in panels:
        document = json.loads(panel.defect_map)
        maps.append((panel.width, panel.height, document["defects"]))
        decided = jobs.get(panel.id, {}).get("decided")
        latest = jobs.get(panel.id, {}).get("latest")
        worst_before = worst_after = None
        if decided is not None and decided.result:
            reference = decided.policy.rule["reference"]
            worst_before = _worst(decided.result["cases"], "uncorrected_psnr_db", reference)
            worst_after = _worst(decided.result["cases"], "psnr_db", reference)
            thresholds.add(float(decided.policy.rule["min_corrected_psnr_db"]))
            if worst_before is not None:
                before.append(worst_before)
                after.append(worst_after)
        passes = True if panel.iso_pass else (decided.passed if decided is not None else None)
        entry = classes.setdefault(panel.iso_class, {"iso_class": panel.iso_class, "panels": 0, "iso_pass": 0,
                                                     "corrected_pass": 0, "corrected_fail": 0, "pending": 0})
        entry["panels"] += 1
        entry["iso_pass"] += bool(panel.iso_pass)
        entry["corrected_pass"] += passes is True
        entry["corrected_fail"] += passes is False
        entry["pending"] += passes is None
        counts = {name: sum(e["type"] == code for e in document["defects"]) for name, code in DEFECT_TYPES.items()}
        rows.append({
            "panel_id": panel.id, "serial": panel.serial, "revision": panel.revision, "geometry": panel.geometry,
            "width": panel.width, "height": panel.height, "iso_class": panel.iso_class,
            **{f"{name}_defects": n for name, n in counts.items()},
            "iso_pass": bool(panel.iso_pass), "job_id": latest.id if latest else None,
            "job_status": latest.status if latest else None,
            "worst_psnr_before_db": worst_before, "worst_psnr_after_db": worst_after,
            "proven_within_db": _proven_within(decided),
            "correction_passed": decided.passed if decided is not None else None,
            "passes_after_correction": passes,
        })
    by_class = []
    for entry in classes.values():
        n = entry["panels"]
        by_class.append({**entry, "iso_yield": entry["iso_pass"] / n if n else None,
                         "corrected_yield": entry["corrected_pass"] / n if n else None})
    first = panels[0] if panels else None
    bx, by = _bins_for(first.width, first.height, bins_x, bins_y) if first else (bins_x or 1, bins_y or 1)
    heatmap = {"bins_x": bx, "bins_y": by, "panels": len(panels),
               "counts": heatmap_counts(maps, bx, by)}
    psnr = {**_histogram(before, after), "panels": len(before), "thresholds_db": sorted(thresholds)}
    return LotReport(lot=lot, panels=len(panels), by_class=by_class, psnr=psnr, heatmap=heatmap, rows=rows)


def report_of_lot(session, lot: str, *, bins_x: int | None = None, bins_y: int | None = None) -> LotReport:
    """:func:`lot_report` of a stored lot (each serial's newest revision).

    Raises
    ------
    NotFoundError
        When no panel is registered in the lot.
    """
    from . import crud
    from .errors import NotFoundError

    panels, _ = crud.list_panels(session, lot=lot, limit=None)
    if not panels:
        raise NotFoundError(f"no panel is registered in lot {lot!r}")
    return lot_report(lot, panels, crud.latest_jobs(session, [p.id for p in panels]), bins_x=bins_x, bins_y=bins_y)


def csv_export(report: LotReport) -> str:
    """One CSV row per panel of the lot (newest revision of each serial), newest first."""
    out = io.StringIO()
    columns = ["panel_id", "serial", "revision", "geometry", "width", "height", "iso_class",
               *(f"{name}_defects" for name in DEFECT_TYPES), "iso_pass", "job_id", "job_status",
               "worst_psnr_before_db", "worst_psnr_after_db", "proven_within_db", "correction_passed",
               "passes_after_correction"]
    writer = csv.DictWriter(out, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in report.rows:
        writer.writerow({k: ("inf" if isinstance(v, float) and math.isinf(v) else "" if v is None else v)
                         for k, v in row.items()})
    return out.getvalue()


# --------------------------------------------------------------------------------------------
# Drawing
# --------------------------------------------------------------------------------------------


def heatmap_png(counts: np.ndarray, panels: int, *, width_px: int = 480) -> tuple[str, float]:
    """A heat map as a PNG data URI (magma colour map, nearest-neighbour scaled): ``(uri, max density)``.

    The colour shows defects per panel in each bin, from 0 (black) to the grid's maximum.
    """
    import imageio.v3 as iio
    from matplotlib import colormaps

    density = counts / max(panels, 1)
    peak = float(density.max()) if density.size else 0.0
    scaled = density / peak if peak > 0 else density
    rgb = (colormaps["magma"](scaled)[..., :3] * 255).astype(np.uint8)
    scale = max(1, width_px // counts.shape[1])
    rgb = np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)
    data = iio.imwrite("<bytes>", rgb, extension=".png")
    return "data:image/png;base64," + base64.b64encode(data).decode(), peak


def histogram_svg(psnr: dict, *, width: int = 560, height: int = 220) -> str:
    """An inline SVG histogram of worst PSNR per panel before (grey) and after (green) correction.

    Dashed red lines mark the policy thresholds. Only numbers go into the markup.
    """
    edges, before, after = psnr["edges_db"], psnr["before"], psnr["after"]
    left, bottom, top, right = 44, 30, 10, 10
    plot_w, plot_h = width - left - right, height - top - bottom
    n = max(len(before), 1)
    peak = max([*before, *after, 1])
    low, high = edges[0], edges[-1]

    def x_of(db):
        return left + plot_w * (db - low) / (high - low)

    parts = [f'<svg width="{width}" height="{height}" '
             f'viewBox="0 0 {width} {height}" role="img" aria-label="PSNR histogram" id="psnr-histogram">',
             f'<rect x="{left}" y="{top}" width="{plot_w}" height="{plot_h}" fill="#fafbfd" stroke="#ccd"/>']
    bar = plot_w / n
    for i, (b, a) in enumerate(zip(before, after)):
        for count, offset, colour, series in ((b, 0.08, "#9aa3b5", "before"), (a, 0.5, "#3f8f5a", "after")):
            if count:
                h = plot_h * count / peak
                parts.append(f'<rect class="{series}" data-count="{count}" x="{left + bar * (i + offset):.1f}" '
                             f'y="{top + plot_h - h:.1f}" width="{bar * 0.42:.1f}" height="{h:.1f}" '
                             f'fill="{colour}"/>')
    for threshold in psnr.get("thresholds_db", []):
        if low <= threshold <= high:
            x = x_of(threshold)
            parts.append(f'<line x1="{x:.1f}" x2="{x:.1f}" y1="{top}" y2="{top + plot_h}" stroke="#b42318" '
                         f'stroke-dasharray="4 3"/>')
    step = max(1, math.ceil(len(edges) / 10))
    for e in edges[::step]:
        parts.append(f'<text x="{x_of(e):.1f}" y="{height - 12}" font-size="11" text-anchor="middle" '
                     f'fill="#445">{e:g}</text>')
    parts.append(f'<text x="{left + plot_w / 2:.0f}" y="{height - 1}" font-size="11" text-anchor="middle" '
                 f'fill="#445">worst retinal PSNR per panel (dB)</text>')
    parts.append(f'<text x="{left - 6}" y="{top + 10}" font-size="11" text-anchor="end" fill="#445">{peak}</text>')
    parts.append(f'<text x="{left - 6}" y="{top + plot_h}" font-size="11" text-anchor="end" fill="#445">0</text>')
    parts.append("</svg>")
    return "".join(parts)
