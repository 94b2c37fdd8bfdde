"""Reading a submitted defect map: which format it is, and that it fits the panel.

Every failure is a :class:`~defectfix.errors.DefectMapError` whose message names the problem
(malformed JSON at line/column, a coordinate out of range, an image that is not a mask, a
panel size that does not match the geometry); nothing else escapes.
"""

from __future__ import annotations

import struct
from pathlib import PurePath

from ..defects import DefectMap
from ..errors import DefectMapError
from ..optics import DisplayGeometry

__all__ = ["FORMATS", "detect_format", "read_defect_map", "submit_panel"]

FORMATS = ("json", "csv", "png")
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_MEDIA_TYPES = {"application/json": "json", "text/csv": "csv", "image/png": "png"}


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


def _parse(data, fmt: str, width: int, height: int) -> DefectMap:
    if isinstance(data, dict):
        return DefectMap.from_json_dict(data)
    if fmt == "png":
        _check_png_header(data if isinstance(data, bytes) else b"", width, height)
        return DefectMap.from_bytes(data, fmt)
    if fmt == "csv":
        try:
            return DefectMap.from_bytes(data, fmt)  # the file's own '# width=' / '# height=' lines
        except DefectMapError as error:
            if "does not give the panel" not in str(error):
                raise
        return DefectMap.from_bytes(data, fmt, width=width, height=height)
    return DefectMap.from_bytes(data, fmt)


def read_defect_map(data, fmt: str, geometry: DisplayGeometry) -> DefectMap:
    """Parse a defect map for `geometry`'s panel.

    Parameters
    ----------
    data : bytes, str or dict
        The file's bytes (or text), or an already decoded JSON document.
    fmt : {'json', 'csv', 'png'}
    geometry : DisplayGeometry
        The map must be ``display_width_px`` x ``display_height_px`` (a CSV file without
        ``# width=`` / ``# height=`` lines is taken to be).

    Raises
    ------
    DefectMapError
    """
    width, height = geometry.display_width_px, geometry.display_height_px
    try:
        defects = _parse(data, fmt, width, height)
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

    defects = read_defect_map(data, fmt, state.geometries.get(geometry))
    return crud.register_panel(state.db, serial=serial, lot=lot, geometry=geometry, defects=defects,
                               policy=state.policy)
