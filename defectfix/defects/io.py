"""Defect map files: JSON (``.json``), CSV (``.csv``) and an 8-bit RGB PNG mask (``.png``).

Formats are documented on :meth:`defectfix.defects.DefectMap.read`. The readers build maps
through the map type they are given (``map_type.from_columns``, ``map_type.from_arrays``), so
this module knows the formats and nothing of the model's validation.

Each reader takes a whole file's entries at once (one regular-expression match per CSV column,
one lookup per distinct channel text, NumPy checks in the model), and only when that fast read
meets something it does not accept does it read again entry by entry, line by line, to name
the first bad entry with the message it always gave.
"""

from __future__ import annotations

import csv
import io
import json
import re
from itertools import repeat
from operator import eq, itemgetter
from pathlib import Path

import numpy as np

from ..errors import DefectMapError
from .iso import TYPE_STUCK, is_int

__all__ = [
    "CHANNEL_LETTERS",
    "FORMATS",
    "channel_name",
    "parse_channel",
    "entry_error",
    "json_dict",
    "from_json_dict",
    "check_format",
    "format_from_suffix",
    "encode",
    "decode",
    "read",
    "write",
]

CHANNEL_LETTERS = ("r", "g", "b")
"""Channel letters of sub-pixels 0, 1, 2."""
FORMATS = ("json", "csv", "png")
"""Supported file formats (also the file suffixes)."""
_JSON_FORMAT_NAME = "defectfix-defect-map"
_JSON_VERSION = 1
_CSV_HEADER = ("x", "y", "type", "channel", "state")
_PNG_GOOD, _PNG_OFF, _PNG_ON = 128, 0, 255


def channel_name(channel):
    """The letter ``'r'``, ``'g'`` or ``'b'`` of channel 0, 1 or 2."""
    return CHANNEL_LETTERS[channel]


def parse_channel(value):
    """Channel as 0..2 from an int or a letter; None when it is not one."""
    if isinstance(value, str):
        letter = value.strip().lower()
        if letter in CHANNEL_LETTERS:
            return CHANNEL_LETTERS.index(letter)
        if letter in ("0", "1", "2"):
            return int(letter)
        return None
    if is_int(value) and 0 <= value <= 2:
        return int(value)
    return None


def entry_error(index, message):
    """A DefectMapError about entry `index`; readers use ``defect_index`` to add a location."""
    error = DefectMapError(f"defect #{index}: {message}")
    error.defect_index = index
    return error


def json_dict(defect_map):
    """Return the map as a JSON-serialisable dict (the ``.json`` file format).

    Parameters
    ----------
    defect_map : DefectMap

    Returns
    -------
    data : dict
        ``{"format": "defectfix-defect-map", "version": 1, "width": W, "height": H,
        "defects": [{"x": .., "y": .., "type": ..}, ...]}``; type 3 entries add
        ``"channel": "r" | "g" | "b"`` and ``"state": 0 | 1``.
    """
    entries = []
    for d in defect_map.defects:
        entry = {"x": d.x, "y": d.y, "type": d.type}
        if d.type == TYPE_STUCK:
            entry["channel"] = channel_name(d.channel)
            entry["state"] = d.state
        entries.append(entry)
    return {
        "format": _JSON_FORMAT_NAME,
        "version": _JSON_VERSION,
        "width": defect_map.width,
        "height": defect_map.height,
        "defects": entries,
    }


def from_json_dict(map_type, data, *, width=None, height=None):
    """Build a ``map_type`` from the dict :func:`json_dict` returns.

    The reader behind :meth:`DefectMap.from_json_dict`, whose docstring gives the keys, options
    and errors; ``map_type`` is passed in so that this module does not import the model.
    """
    if not isinstance(data, dict):
        raise DefectMapError(
            f"a defect map must be a JSON object, got {type(data).__name__}"
        )
    if "format" in data and data["format"] != _JSON_FORMAT_NAME:
        raise DefectMapError(
            f"'format' is {data['format']!r}, expected {_JSON_FORMAT_NAME!r}"
        )
    if "version" in data and data["version"] != _JSON_VERSION:
        raise DefectMapError(
            f"'version' {data['version']!r} is not supported (only {_JSON_VERSION})"
        )
    for key in ("width", "height", "defects"):
        if key not in data:
            raise DefectMapError(f"missing key {key!r}")
    size = {}
    for key in ("width", "height"):
        if not is_int(data[key]) or data[key] <= 0:
            raise DefectMapError(f"'{key}' must be a positive integer, got {data[key]!r}")
        size[key] = data[key]
    _check_expected_size(size["width"], size["height"], width, height)
    entries = data["defects"]
    if not isinstance(entries, list):
        raise DefectMapError(f"'defects' must be a list, got {type(entries).__name__}")
    columns = _json_columns(entries)
    if columns is None:
        columns = _json_columns_per_entry(entries)
    return map_type.from_columns(size["width"], size["height"], *columns)



def _json_columns(entries):
    """The five field columns of JSON entries, read all at once; None when some entry is not a
    plain dict with its keys (:func:`_json_columns_per_entry` then names it)."""
    if entries and set(map(type, entries)) != {dict}:
        return None
    try:
        xs, ys, kinds = (list(map(itemgetter(key), entries)) for key in ("x", "y", "type"))
    except KeyError:
        return None
    n = len(entries)
    has_keys = np.ones(n, dtype=bool)
    for key in ("channel", "state"):
        has_keys &= np.fromiter(map(dict.__contains__, entries, repeat(key)), dtype=bool, count=n)
    if not has_keys.all():  # an absent key reads as None on a type 1 or 2 entry, an error on type 3
        try:
            stuck = np.fromiter(map(eq, kinds, repeat(TYPE_STUCK)), dtype=bool, count=n)
        except (TypeError, ValueError):  # a 'type' whose == is not a bool: the per-entry check
            return None
        if (stuck & ~has_keys).any():
            return None
    channels, states = (list(map(dict.get, entries, repeat(key))) for key in ("channel", "state"))
    return xs, ys, kinds, channels, states


def _json_columns_per_entry(entries):
    """:func:`_json_columns` one entry at a time, raising for the first bad entry."""
    defects = []
    for index, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise entry_error(index, f"expected an object, got {type(entry).__name__}")
        for key in ("x", "y", "type"):
            if key not in entry:
                raise entry_error(index, f"missing key {key!r}")
        kind = entry["type"]
        if kind == TYPE_STUCK:
            for key in ("channel", "state"):
                if key not in entry:
                    raise entry_error(index, f"missing key {key!r} of a type 3 defect")
        defects.append((entry["x"], entry["y"], kind, entry.get("channel"), entry.get("state")))
    return tuple(zip(*defects)) if defects else ((),) * 5


def check_format(fmt):
    """The format name (``'json'``, ``'csv'``, ``'png'``) of ``fmt`` ('.PNG' etc.), else a DefectMapError."""
    name = str(fmt).strip().lower().lstrip(".")
    if name not in FORMATS:
        raise DefectMapError(
            f"unknown defect map format {fmt!r}: use one of {', '.join(FORMATS)}"
        )
    return name


def format_from_suffix(path):
    """The format of a file by its suffix, else a DefectMapError naming the path."""
    suffix = path.suffix.lower()
    if suffix.lstrip(".") not in FORMATS:
        raise DefectMapError(
            f"unsupported defect map suffix {suffix or '(none)'!r} of '{path}': use one of "
            + ", ".join("." + f for f in FORMATS)
        )
    return suffix.lstrip(".")


def _check_expected_size(width, height, expected_width, expected_height):
    if expected_width is not None and expected_width != width:
        raise DefectMapError(
            f"the map is for a {width} x {height} panel but width={expected_width!r} was given"
        )
    if expected_height is not None and expected_height != height:
        raise DefectMapError(
            f"the map is for a {width} x {height} panel but height={expected_height!r} "
            "was given"
        )


def decode(map_type, data, fmt, *, width=None, height=None, source="<bytes>"):
    """Parse a defect map of format ``fmt`` (see :meth:`DefectMap.from_bytes`); errors name ``source``."""
    fmt = check_format(fmt)
    try:
        if fmt == "png":
            if isinstance(data, str):
                raise DefectMapError("PNG data must be bytes, got str")
            return _parse_png(map_type, data, width=width, height=height)
        text = data if isinstance(data, str) else _decode(data)
        if fmt == "json":
            return _parse_json(map_type, text, width=width, height=height)
        return _parse_csv(map_type, text, width=width, height=height)
    except DefectMapError as error:
        message = str(error)
        if message.startswith("is not"):
            raise DefectMapError(f"'{source}' {message}") from None
        raise DefectMapError(f"{source}: {message}") from None


def _decode(data):
    try:
        return bytes(data).decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise DefectMapError(f"not UTF-8 text (byte {error.start})") from None


def _json_text(defect_map):
    data = json_dict(defect_map)
    head = ",\n".join(
        f"  {json.dumps(key)}: {json.dumps(data[key])}"
        for key in ("format", "version", "width", "height")
    )
    body = ",\n".join("    " + json.dumps(entry) for entry in data["defects"])
    defects = "[\n" + body + "\n  ]" if body else "[]"
    return "{\n" + head + ',\n  "defects": ' + defects + "\n}\n"


def _parse_json(map_type, text, *, width, height):
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        what = error.msg.removesuffix(" at")  # e.g. the stdlib's "Invalid control character at"
        raise DefectMapError(
            f"malformed JSON: {what} at line {error.lineno} column {error.colno}"
        ) from None
    except RecursionError:  # the stdlib decoder recurses once per nested array or object
        raise DefectMapError("malformed JSON: nested too deeply for a defect map") from None
    except ValueError as error:  # e.g. an integer of more than 4,300 digits
        raise DefectMapError(f"malformed JSON: {error}") from None
    return from_json_dict(map_type, data, width=width, height=height)


def _csv_text(defect_map):
    out = io.StringIO()
    out.write(f"# width={defect_map.width}\n# height={defect_map.height}\n")
    out.write(",".join(_CSV_HEADER) + "\n")
    for d in defect_map.defects:
        if d.type == TYPE_STUCK:
            out.write(f"{d.x},{d.y},{d.type},{channel_name(d.channel)},{d.state}\n")
        else:
            out.write(f"{d.x},{d.y},{d.type},,\n")
    return out.getvalue()


# At most 4,000 digits: Python refuses to convert strings of more than 4,300 digits with a
# bare ValueError, and no valid field comes near that.
_CSV_INT = re.compile(r"[+-]?\d{1,4000}")
_SIZE_COMMENT = re.compile(r"#\s*(width|height)\s*[=:]\s*(.*?)\s*$", re.IGNORECASE)


def _csv_int(text, name, lineno):
    text = text.strip()
    if not _CSV_INT.fullmatch(text):
        shown = text if len(text) <= 40 else text[:40] + "..."
        raise DefectMapError(f"line {lineno}: {name}={shown!r} is not an integer of at most 4,000 digits")
    return int(text)


_CSV_INT_LINES = re.compile(r"[+-]?\d{1,4000}(?:\n[+-]?\d{1,4000})*")
"""Integers one per line: a whole column of stripped CSV fields checked by one match."""


def _size_comment(stripped, lineno, size):
    """Read a ``# width=W`` / ``# height=H`` comment line into ``size`` (others are ignored)."""
    match = _SIZE_COMMENT.fullmatch(stripped)
    if match:
        key = match.group(1).lower()
        value = _csv_int(match.group(2), key, lineno)
        if value <= 0:
            raise DefectMapError(f"line {lineno}: {key}={value} is not positive")
        if size[key] is not None and size[key] != value:
            raise DefectMapError(
                f"line {lineno}: {key}={value} contradicts {key}={size[key]} above"
            )
        size[key] = value


def _csv_columns(text):
    """``(size, line numbers, five field columns)`` of CSV text, each column read at once; None
    on anything :func:`_csv_columns_per_line` must look at (it names the bad line)."""
    stripped = list(map(str.strip, text.splitlines()))
    size = {"width": None, "height": None}
    content = []
    try:
        for lineno, line in enumerate(stripped, start=1):
            if line[:1] == "#":
                _size_comment(line, lineno, size)
            elif line:
                content.append(lineno)
    except DefectMapError:
        return None
    if not content:
        return None
    header = stripped[content[0] - 1]
    lines = content[1:]
    rows = [stripped[lineno - 1] for lineno in lines]
    body = "\n".join(rows)
    # Without quotes (or NULs) the csv module splits a line exactly at its commas.
    if '"' in header or '"' in body or "\x00" in header or "\x00" in body:
        return None
    if tuple(f.strip().lower() for f in header.split(",")) != _CSV_HEADER:
        return None
    if not rows:
        return size, lines, ((),) * len(_CSV_HEADER)
    fields = [row.split(",") for row in rows]
    if set(map(len, fields)) != {len(_CSV_HEADER)}:
        return None
    texts = [list(map(str.strip, column)) for column in zip(*fields)]
    if not all(_CSV_INT_LINES.fullmatch("\n".join(column)) for column in texts[:3]):
        return None
    xs, ys, kinds = (list(map(int, column)) for column in texts[:3])
    channel_of = {t: None if t == "" else parse_channel(t) for t in set(texts[3])}
    state_of = {t: int(t) if _CSV_INT.fullmatch(t) else None for t in set(texts[4]) if t}
    if any(t and channel_of[t] is None for t in channel_of) or None in state_of.values():
        return None
    state_of[""] = None
    channels = list(map(channel_of.__getitem__, texts[3]))
    states = list(map(state_of.__getitem__, texts[4]))
    return size, lines, (xs, ys, kinds, channels, states)


def _csv_columns_per_line(text):
    """:func:`_csv_columns` one line at a time, raising for the first bad line."""
    size = {"width": None, "height": None}
    header_seen = False
    defects, lines = [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            _size_comment(stripped, lineno, size)
            continue
        fields = [f.strip() for f in next(csv.reader([stripped]))]
        if not header_seen:
            if tuple(f.lower() for f in fields) != _CSV_HEADER:
                raise DefectMapError(
                    f"line {lineno}: expected the header {','.join(_CSV_HEADER)!r}, "
                    f"got {stripped!r}"
                )
            header_seen = True
            continue
        if len(fields) != len(_CSV_HEADER):
            raise DefectMapError(
                f"line {lineno}: expected {len(_CSV_HEADER)} fields "
                f"({','.join(_CSV_HEADER)}), got {len(fields)}: {stripped!r}"
            )
        x, y, kind = (_csv_int(v, n, lineno) for v, n in zip(fields[:3], _CSV_HEADER))
        channel_text, state_text = fields[3], fields[4]
        channel = None
        if channel_text:
            channel = parse_channel(channel_text)
            if channel is None:
                raise DefectMapError(
                    f"line {lineno}: channel={channel_text!r} is not r, g, b or 0..2"
                )
        state = _csv_int(state_text, "state", lineno) if state_text else None
        defects.append((x, y, kind, channel, state))
        lines.append(lineno)
    if not header_seen:
        raise DefectMapError(f"no CSV header line {','.join(_CSV_HEADER)!r}")
    return size, lines, (tuple(zip(*defects)) if defects else ((),) * len(_CSV_HEADER))


def _parse_csv(map_type, text, *, width, height):
    parsed = _csv_columns(text)
    if parsed is None:
        parsed = _csv_columns_per_line(text)
    size, lines, columns = parsed
    if width is not None:
        size["width"] = width
    if height is not None:
        size["height"] = height
    missing = [key for key in ("width", "height") if size[key] is None]
    if missing:
        raise DefectMapError(
            f"the CSV file does not give the panel {' and '.join(missing)}: pass width= and "
            "height=, or add '# width=W' and '# height=H' lines before the header"
        )
    try:
        return map_type.from_columns(size["width"], size["height"], *columns)
    except DefectMapError as error:
        index = getattr(error, "defect_index", None)
        if index is None:
            raise
        raise DefectMapError(f"line {lines[index]}: {error}") from None


def _png_bytes(defect_map):
    import imageio.v3 as iio

    mask, values = defect_map.fixed_mask, defect_map.fixed_values
    image = np.full(mask.shape, _PNG_GOOD, dtype=np.uint8)
    image[mask & (values == 1)] = _PNG_ON
    image[mask & (values == 0)] = _PNG_OFF
    return iio.imwrite("<bytes>", image, plugin="pillow", extension=".png")


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _parse_png(map_type, data, *, width, height):
    import imageio.v3 as iio

    data = bytes(data)
    if not data.startswith(_PNG_SIGNATURE):
        raise DefectMapError("is not a PNG file (it does not start with the PNG signature)")
    try:
        image = iio.imread(data, plugin="pillow", extension=".png")
    except Exception as error:  # imageio raises OSError, ValueError or a plugin's error
        # imageio hides some of Pillow's reasons ("Truncated File Read") behind a message about
        # its plugin, which says nothing about the file
        reason = error.__cause__ if error.__cause__ is not None and "plugin" in str(error) else error
        raise DefectMapError(f"cannot decode the PNG file: {reason}") from None
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in (3, 4):
        channels = 1 if image.ndim == 2 else (image.shape[2] if image.ndim == 3 else None)
        kind = {1: "grayscale", 2: "grayscale + alpha"}.get(channels, f"{channels}-channel")
        raise DefectMapError(
            "is not a defect mask: expected an 8-bit RGB image, got a "
            f"{kind} image of dtype {image.dtype} and shape {image.shape}"
        )
    image = image[:, :, :3]
    rows, cols = image.shape[:2]
    if (width is not None and width != cols) or (height is not None and height != rows):
        raise DefectMapError(
            f"the mask is {cols} x {rows} pixels but the panel is "
            f"{width if width is not None else cols} x {height if height is not None else rows}"
        )
    bad = (image != _PNG_GOOD) & (image != _PNG_OFF) & (image != _PNG_ON)
    if bad.any():
        y, x, c = (int(i) for i in np.argwhere(bad)[0])
        raise DefectMapError(
            f"is not a defect mask: found value {int(image[y, x, c])} at x={x}, y={y}, "
            f"channel {channel_name(c)} (expected {_PNG_GOOD} good, {_PNG_OFF} stuck off, "
            f"{_PNG_ON} stuck on)"
        )
    return map_type.from_arrays(image != _PNG_GOOD, image == _PNG_ON)


def encode(defect_map, fmt):
    """The bytes of ``defect_map`` in format ``fmt`` (``'json'``, ``'csv'`` or ``'png'``)."""
    fmt = check_format(fmt)
    if fmt == "json":
        return _json_text(defect_map).encode("utf-8")
    if fmt == "csv":
        return _csv_text(defect_map).encode("utf-8")
    return _png_bytes(defect_map)


def read(map_type, path, *, width=None, height=None):
    """Read a defect map file, choosing the format by suffix (see :meth:`DefectMap.read`)."""
    path = Path(path)
    fmt = format_from_suffix(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        reason = error.strerror or str(error)
        raise DefectMapError(f"cannot read defect map '{path}': {reason}") from None
    return decode(map_type, data, fmt, width=width, height=height, source=str(path))


def write(defect_map, path):
    """Write ``defect_map`` to ``path``, choosing the format by suffix (see :meth:`DefectMap.write`)."""
    path = Path(path)
    data = encode(defect_map, format_from_suffix(path))
    try:
        path.write_bytes(data)
    except OSError as error:
        reason = error.strerror or str(error)
        raise DefectMapError(f"cannot write defect map '{path}': {reason}") from None
