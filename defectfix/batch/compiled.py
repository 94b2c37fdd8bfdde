"""The batch's per-panel compiled correction (``defectfix batch ... --compiled``).

For every panel of the lot, after its correction jobs: the panel's compiled correction for the
batch's shared P (:func:`defectfix.compiled.compile_panel`), written as
``panels/<panel>/compiled.dfc`` (the firmware table) with its summary ``compiled.dfc.json`` (size against P, PSNR of
compiled + 0 / + 2 on the batch's views; :func:`defectfix.compiled.write_compiled_artifact`),
and one row per panel in ``compiled.csv``. What a headset's firmware would be flashed with.

Resume: a panel whose summary carries the same key (map bytes, geometry, pupils, projection
options, hops, tolerance, radius, views) and whose operator file has the recorded size is not
compiled again.
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import time
from pathlib import Path

from ..compiled.artifact import COMPILED_FILE  # a panel's operator file, beside its per-view folders

__all__ = ["COMPILED_FILE", "compile_lot"]

log = logging.getLogger(__name__)

_FIELDS = ("panel", "status", "error", "defective_subpixels", "nnz", "megabytes", "size_vs_p", "file_megabytes",
           "compile_s", "resumed")


def _key(source_bytes: bytes, settings, views: dict, options: dict) -> str:
    import numpy as np

    digest = hashlib.sha256(source_bytes)
    digest.update(settings.geometry.key().encode())
    digest.update(repr((str(settings.spec.pupils), sorted(settings.spec.projection_options.items()),
                        sorted(options.items()))).encode())
    for name in sorted(views):
        view = np.ascontiguousarray(views[name], dtype=np.float32)
        digest.update(name.encode() + repr(view.shape).encode() + view.tobytes())
    return digest.hexdigest()


def _finished(folder: Path, key: str) -> dict | None:
    try:
        summary = json.loads((folder / f"{COMPILED_FILE}.json").read_text())
        if summary.get("batch_key") == key and (folder / COMPILED_FILE).stat().st_size == summary["file_bytes"]:
            return summary
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass
    return None


def compile_lot(sources, settings, views: dict, out_dir, projection, *, resume: bool = True,
                options: dict | None = None, progress=None) -> list[dict]:
    """Compile and write every panel's correction; returns one row per panel (also ``compiled.csv``).

    Parameters
    ----------
    sources : list of MapSource
        The lot's defect maps.
    settings : BatchSettings
    views : dict of str to ndarray
        The batch's views (the operator is scored on each).
    out_dir : path
        The batch's output folder.
    projection : Projection or EyeboxProjection
        The batch's P (shared by every panel).
    resume : bool
        Keep a panel's artifact written with the same inputs.
    options : dict, optional
        ``hops``, ``tolerance``, ``radius`` for :func:`defectfix.compiled.compile_correction`.
    progress : callable(done, total), optional

    Returns
    -------
    list of dict
        ``panel``, ``status`` ('ok' or 'error'), ``error``, ``defective_subpixels``, ``nnz``,
        ``megabytes``, ``size_vs_p``, ``compile_s``, ``resumed`` and, per view,
        ``psnr_<view>_defective`` / ``_compiled_0`` / ``_compiled_2`` (dB).
    """
    from ..compiled import compile_panel, write_compiled_artifact
    from ..defects import DefectMap
    from ..errors import DefectfixError

    options = dict(options or {})
    headroom = float(getattr(settings, "headroom", 0.0) or 0.0)
    if headroom:  # scored on the dimmed content the batch corrects (defectfix.headroom)
        from ..headroom import apply_headroom

        views = {name: apply_headroom(view, headroom) for name, view in views.items()}
    out_dir = Path(out_dir)
    geometry = settings.geometry
    rows = []
    for done, source in enumerate(sources, 1):
        folder = out_dir / "panels" / source.panel
        row = {"panel": source.panel, "status": "ok", "error": "", "resumed": False}
        try:
            data = source.path.read_bytes()
            key = _key(data, settings, views, options)
            summary = _finished(folder, key) if resume else None
            if summary is not None:
                row["resumed"] = True
            else:
                defects = DefectMap.from_bytes(data, source.path.suffix.lower().lstrip("."),
                                               width=geometry.display_width_px, height=geometry.display_height_px)
                start = time.perf_counter()
                compiled, _ = compile_panel(geometry, defects, projection=projection, **options)
                folder.mkdir(parents=True, exist_ok=True)
                summary = write_compiled_artifact(compiled, folder / COMPILED_FILE, projection=projection,
                                                  geometry=geometry, views=views,
                                                  extra={"batch_key": key, "panel": source.panel,
                                                         "batch_seconds": time.perf_counter() - start})
        except (DefectfixError, OSError) as exc:
            row.update(status="error", error=str(exc))
            log.warning("%s: no compiled correction: %s", source.panel, exc)
            rows.append(row)
            continue
        row.update(defective_subpixels=summary["defective_subpixels"], nnz=summary["nnz"],
                   megabytes=summary["nbytes"] / 1e6, size_vs_p=summary.get("size_vs_p"),
                   file_megabytes=summary["file_bytes"] / 1e6,
                   compile_s=summary["compile"]["compile_seconds"])
        for view, scores in summary.get("psnr_db", {}).items():
            for label, value in scores.items():
                row[f"psnr_{view}_{label.replace('compiled + ', 'compiled_')}"] = value
        rows.append(row)
        if progress is not None:
            progress(done, len(sources))
    _write_csv(out_dir / "compiled.csv", rows)
    return rows


def _write_csv(path: Path, rows: list[dict]) -> None:
    fields = list(_FIELDS) + sorted({k for r in rows for k in r} - set(_FIELDS))
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
