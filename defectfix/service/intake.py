"""Reading a submitted defect map: which format it is, and that it fits the panel.

Every failure is a :class:`~defectfix.errors.DefectMapError` whose message names the problem
(malformed JSON at line/column, a coordinate out of range, an image that is not a mask, a
panel size that does not match the geometry, more defects than the panel can have); nothing
else escapes.

The cost of reading a map is bounded by what the panel can hold. Before the map is built, cheap
checks refuse, with the reason, a file whose declared panel size is not the geometry's (so a
``# width=10**20`` never reaches the defect model), one with more entries than
:func:`defect_limit` (three per pixel, or the service's ``max_defects`` if lower), and CSV lines
longer than any defect row needs.
"""

from __future__ import annotations

import re
import struct
from pathlib import PurePath

from ..defects import DefectMap
from ..errors import DefectMapError
from ..optics import DisplayGeometry

__all__ = ["FORMATS", "MAX_CSV_LINE", "MAX_CSV_OTHER_LINES", "defect_limit", "detect_format", "read_defect_map",
           "submit_panel"]

FORMATS = ("json", "csv", "png")
MAX_CSV_LINE = 256
"""Longest CSV line accepted, in bytes (a defect row needs about 20)."""
MAX_CSV_OTHER_LINES = 1024
"""Most header, comment and blank lines a CSV defect map may have besides its rows."""
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_MEDIA_TYPES = {"application/json": "json", "text/csv": "csv", "image/png": "png"}
_CSV_SIZE_LINE = re.compile(rb"^[ \t]*#[ \t]*(width|height)[ \t]*[=:][ \t]*(.*?)[ \t]*\r?$", re.IGNORECASE | re.MULTILINE)


def defect_limit(geometry: DisplayGeometry, max_defects: int | None = None) -> int:
    """Most defects a map of `geometry`'s panel may list: one per sub-pixel, at most `max_defects`."""
    panel = 3 * geometry.display_width_px * geometry.display_height_px
    return panel if max_defects is None else min(panel, max_defects)


def detect_format(data: bytes, *, declared: str | None = None, filename: str | None = None,
                  content_type: str | None = None) -> str:
    """The defect map format: `declared` if given, else the file suffix, the media type, the bytes."""
    if declared:
        name = declared.strip().lower().lstrip(".")
        if name not in FORMATS:
            raise DefectMapError(f"unknown defect map format {declared!r}: use one of {', '.join(FORMATS)}")
        return name
    suffix = PurePath(filename).suffix.lower().lstrip(".") if filename else ""
    if suffix in FORMATS:
        return suffix
    media = (content_type or "").split(";")[0].strip().lower()
    if media in _MEDIA_TYPES:
        return _MEDIA_TYPES[media]
    if data.startswith(_PNG_MAGIC):
        return "png"
    return "json" if data.lstrip()[:1] in (b"{", b"[") else "csv"


def _check_png_header(data: bytes, width: int, height: int) -> None:
    """Refuse a PNG of the wrong size from its header, before decoding a possibly huge image."""
    if not data.startswith(_PNG_MAGIC) or len(data) < 24 or data[12:16] != b"IHDR":
        raise DefectMapError("is not a defect mask: the data is not a PNG file")
    cols, rows = struct.unpack(">II", data[16:24])
    if (cols, rows) != (width, height):
        raise DefectMapError(f"the mask is {cols} x {rows} pixels but the panel is {width} x {height}")


def _too_many(count: int, limit: int, width: int, height: int) -> DefectMapError:
    return DefectMapError(f"the map lists {count} defects, more than the {limit} a {width} x {height} panel "
                          f"may have (one per sub-pixel, or the service's max_defects limit)")


def _geometry_text(geometry: DisplayGeometry) -> str:
    return f"geometry {geometry.name!r} has a {geometry.display_width_px} x {geometry.display_height_px} panel"


def _check_document(data: dict, geometry: DisplayGeometry, limit: int) -> None:
    """Size and entry count of a decoded JSON map, before the defect model sees it."""
    width, height = geometry.display_width_px, geometry.display_height_px
    declared = (data.get("width"), data.get("height"))
    if all(type(v) is int for v in declared) and declared != (width, height):
        raise DefectMapError(f"the map is for a {declared[0]} x {declared[1]} panel but {_geometry_text(geometry)}")
    entries = data.get("defects")
    if isinstance(entries, list) and len(entries) > limit:
        raise _too_many(len(entries), limit, width, height)


def _check_csv(data: bytes, geometry: DisplayGeometry, limit: int) -> None:
    """Line count and length, and any '# width=' / '# height=' line, of a CSV map (bytes scans in C)."""
    width, height = geometry.display_width_px, geometry.display_height_px
    lines = data.count(b"\n") + (not data.endswith(b"\n"))
    if lines > limit + MAX_CSV_OTHER_LINES:
        raise DefectMapError(f"the file has {lines} lines: a map of a {width} x {height} panel has at most "
                             f"{limit} defect rows and {MAX_CSV_OTHER_LINES} other lines")
    longest = max(map(len, data.split(b"\n")))
    if longest > MAX_CSV_LINE:
        raise DefectMapError(f"a line is {longest} bytes long; defect map lines have at most {MAX_CSV_LINE}")
    expected = {b"width": width, b"height": height}
    for match in _CSV_SIZE_LINE.finditer(data):
        key, value = match.group(1).lower(), match.group(2)
        if value.strip() != str(expected[key]).encode():
            shown = value.decode("utf-8", "replace")[:40]
            raise DefectMapError(f"the file says {key.decode()}={shown} but {_geometry_text(geometry)}")


def _parse(data, fmt: str, geometry: DisplayGeometry, limit: int) -> DefectMap:
    width, height = geometry.display_width_px, geometry.display_height_px
    if isinstance(data, dict):
        _check_document(data, geometry, limit)
        return DefectMap.from_json_dict(data)
    if isinstance(data, str):
        data = data.encode()
    if fmt == "png":
        _check_png_header(data, width, height)  # decoding is then bounded by the panel's size
        defects = DefectMap.from_bytes(data, fmt)
        if len(defects.defects) > limit:  # a mask can mark every sub-pixel; the policy limit still holds
            raise _too_many(len(defects.defects), limit, width, height)
        return defects
    if fmt == "csv":
        _check_csv(data, geometry, limit)
        return DefectMap.from_bytes(data, fmt, width=width, height=height)
    from .bodies import decode_json

    try:
        document = decode_json(data, "file")
    except ValueError as exc:
        raise DefectMapError(f"malformed JSON: {exc}") from None
    if not isinstance(document, dict):
        raise DefectMapError(f"a defect map must be a JSON object, got {type(document).__name__}")
    _check_document(document, geometry, limit)
    return DefectMap.from_json_dict(document)


def read_defect_map(data, fmt: str, geometry: DisplayGeometry, *, max_defects: int | None = None) -> DefectMap:
    """Parse a defect map for `geometry`'s panel.

    Parameters
    ----------
    data : bytes, str or dict
        The file's bytes (or text), or an already decoded JSON document.
    fmt : {'json', 'csv', 'png'}
    geometry : DisplayGeometry
        The map must be ``display_width_px`` x ``display_height_px`` (a CSV file without
        ``# width=`` / ``# height=`` lines is taken to be).
    max_defects : int, optional
        Policy limit on the entries (besides the panel's three per pixel).

    Raises
    ------
    DefectMapError
    """
    width, height = geometry.display_width_px, geometry.display_height_px
    try:
        defects = _parse(data, fmt, geometry, defect_limit(geometry, max_defects))
    except DefectMapError as error:
        message = str(error)
        for source in ("'<bytes>' ", "<bytes>: "):
            message = message.removeprefix(source)
        raise DefectMapError(f"defect map ({fmt}): {message}") from None
    if (defects.width, defects.height) != (width, height):
        raise DefectMapError(
            f"defect map ({fmt}): the map is for a {defects.width} x {defects.height} panel but geometry "
            f"{geometry.name!r} has a {width} x {height} panel"
        )
    return defects


def submit_panel(state, *, serial: str, lot: str, geometry: str, data, fmt: str):
    """Read a submitted map for the named geometry and register it: ``(panel, created)``.

    Parameters
    ----------
    state : ServiceState
    serial, lot, geometry : str
    data : bytes, str or dict
    fmt : {'json', 'csv', 'png'}

    Raises
    ------
    GeometryError
        For an unknown geometry name.
    DefectMapError
        For a map that is malformed or does not fit the panel.
    ConflictError
        When the same serial and map are registered under another lot or geometry.
    """
    from . import crud

    defects = read_defect_map(data, fmt, state.geometries.get(geometry), max_defects=state.settings.max_defects)
    return crud.register_panel(state.db, serial=serial, lot=lot, geometry=geometry, defects=defects,
                               policy=state.policy)
