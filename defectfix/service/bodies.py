"""Reading request bodies with bounded memory and time, after the caller is authenticated.

The panel routes declare no body parameter, so FastAPI reads nothing before their access check
(a dependency) has passed; then :func:`read_body` streams the body in. A :class:`StreamGuard`
counts, chunk by chunk and at C speed, the bytes that every defect entry needs (``{`` and ``,``
for JSON, a line break for CSV) and refuses the request as soon as they show more defects than
``Settings.max_defects``, before anything is parsed. What a guarded body can then cost:

- memory: the raw body (at most ``max_request_bytes``) plus parsed objects for at most
  ``max_defects`` entries (a few structural bytes more than a legitimate map has);
- time: one pass over the raw bytes in C (counting) plus parsing at most that many entries.

A refused body is read to its end (and dropped) so that the connection stays usable.

Errors: :class:`MalformedBody` (400: the body is not decodable JSON or multipart),
:class:`TooManyDefects` (413: more defects than any map may hold), :class:`UnsupportedMedia`
(415), and FastAPI's ``RequestValidationError`` (422) for fields that do not match the schema.

:func:`read_panel_json` and :func:`read_panel_upload` are what the two registering routes call.
"""

from __future__ import annotations

import json
import math

from fastapi import HTTPException, Request
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

__all__ = ["MalformedBody", "TooManyDefects", "UnsupportedMedia", "StreamGuard", "read_body", "decode_json",
           "parse_multipart", "read_panel_json", "read_panel_upload", "read_small_form"]
_SLACK = 64  # structural bytes of a legitimate document besides its entries (keys, headers, form parts)
_COMMAS_PER_ENTRY = 5  # {"x":1,"y":2,"type":3,"channel":"r","state":1}, and the one between entries
_LINES_PER_ENTRY = 8  # a CSV row is one line; a JSON entry printed with indent takes up to 7
_LINES_BESIDES_ROWS = 1024 + _SLACK  # CSV header and comment lines, multipart headers
_FLOOR = 8192  # each count's lowest limit (see StreamGuard)


class MalformedBody(HTTPException):
    """The body cannot be decoded as its media type says (400)."""

    def __init__(self, detail: str):
        super().__init__(400, detail)


class TooManyDefects(HTTPException):
    """The body lists more defects than a map may hold (413), found while it streamed in."""

    def __init__(self, detail: str):
        super().__init__(413, detail)


class UnsupportedMedia(HTTPException):
    """The body's content-type is not the one the operation reads (415)."""

    def __init__(self, media: str, expected: str):
        super().__init__(415, f"the body must be {expected}, got content-type {media or '(none)'!r}")


class StreamGuard:
    """Counts defect-bearing bytes of a body as it streams in; trips past `max_defects` entries.

    Each defect entry of a JSON map needs one ``{`` and at most five ``,`` (and at most seven
    lines, printed with indent); each CSV row needs four ``,`` and a line break. None of these bytes can hide in a legitimate document's strings (serials,
    lots and geometry names are plain names), so a document that trips the guard is too long or
    not a defect map. A PNG mask (compressed: each byte about once in 256) does not trip it,
    since no limit is below 8,192 (a 2 MiB PNG; a mask of any panel here compresses to far less).

    Parameters
    ----------
    max_defects : int
    """

    def __init__(self, max_defects: int):
        self.max_defects = max_defects
        self.limits = {b"{": max_defects + _SLACK, b",": _COMMAS_PER_ENTRY * max_defects + _SLACK,
                       b"\n": _LINES_PER_ENTRY * max_defects + _LINES_BESIDES_ROWS}
        # never below _FLOOR: a compressed PNG holds each byte about once in 256, so with a small
        # max_defects a legitimate mask could trip the guard; the parse stage's exact limit still holds
        self.limits = {byte: max(limit, _FLOOR) for byte, limit in self.limits.items()}
        self.counts = dict.fromkeys(self.limits, 0)
        self.tripped: str | None = None

    def feed(self, chunk: bytes) -> None:
        if self.tripped:
            return
        for byte, limit in self.limits.items():
            self.counts[byte] += chunk.count(byte)
            if self.counts[byte] > limit:
                what = {b"{": "JSON objects", b",": "comma-separated values", b"\n": "lines"}[byte]
                self.tripped = (f"the body holds more {what} than a defect map of at most {self.max_defects} "
                                f"defects can (the service's max_defects limit); refused before parsing")
                return


async def read_body(request: Request, guard: StreamGuard) -> bytes:
    """The whole body, fed through `guard`; a tripped guard raises :class:`TooManyDefects`.

    The body size limit is the ASGI middleware's (413 past ``max_request_bytes``). After the
    guard trips, the rest is read and dropped (constant memory) so the connection stays usable.
    """
    parts = []
    async for chunk in request.stream():
        guard.feed(chunk)
        if not guard.tripped:
            parts.append(chunk)
        elif parts:
            parts.clear()  # free what was kept; only drain from here on
    if guard.tripped:
        raise TooManyDefects(guard.tripped)
    return b"".join(parts)


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a JSON number (RFC 8259 has no NaN or Infinity)")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"the number {text} is out of range (it is not a finite double)")
    return value


def decode_json(data: bytes, what: str = "body"):
    """Decode JSON strictly: UTF-8, no NaN/Infinity, no number that overflows; deep nesting is refused.

    Raises
    ------
    ValueError
        Naming the problem and where (``what``: 'body' or the file).
    """
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(f"the {what} is not UTF-8 text (byte {exc.start})") from None
    try:
        return json.loads(text, parse_constant=_refuse_constant, parse_float=_finite_float)
    except json.JSONDecodeError as exc:
        raise ValueError(f"the {what} is not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") \
            from None
    except RecursionError:  # the C decoder stops at the interpreter's recursion limit
        raise ValueError(f"the {what} nests JSON too deeply to be a defect map") from None
    except ValueError as exc:  # our hooks, or an integer of more than 4300 digits
        raise ValueError(f"the {what} is not acceptable JSON: {exc}") from None


async def parse_multipart(request: Request, data: bytes, *, max_fields: int = 8):
    """Parse a multipart/form-data body already read into `data`: ``{name: str or UploadFile}``.

    File parts spool to disk past 1 MiB (Starlette's parser), so parsing adds little memory.

    Raises
    ------
    MalformedBody
        For a body that is not multipart/form-data or whose framing is broken.
    """
    from starlette.formparsers import MultiPartException, MultiPartParser

    media = request.headers.get("content-type", "")
    if not media.lower().startswith("multipart/form-data"):
        raise MalformedBody(f"expected a multipart/form-data body, got content-type {media or '(none)'!r}")

    boundary = _boundary(media)
    if boundary is None:
        raise MalformedBody("broken multipart body: the content-type names no boundary")
    if b"--" + boundary + b"--" not in data:  # the parser would take a truncated body as complete
        raise MalformedBody("broken multipart body: it does not end with its closing boundary (truncated?)")

    async def stream():
        yield data
        yield b""

    parser = MultiPartParser(request.headers, stream(), max_files=1, max_fields=max_fields)
    try:
        form = await parser.parse()
    except MultiPartException as exc:
        raise MalformedBody(f"broken multipart body: {exc.message}") from None
    except Exception as exc:  # python-multipart's own errors on broken framing
        raise MalformedBody(f"broken multipart body: {exc}") from None
    return form


def _boundary(media_type: str) -> bytes | None:
    from starlette.formparsers import parse_options_header

    _, options = parse_options_header(media_type)
    value = options.get(b"boundary")
    return value or None


# --------------------------------------------------------------------------------------------
# The registering routes' bodies, and small forms
# --------------------------------------------------------------------------------------------


def _media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def _validation_error(error: ValidationError) -> RequestValidationError:
    return RequestValidationError([{**e, "loc": ("body", *e["loc"])} for e in error.errors()])


async def read_panel_json(request: Request, max_defects: int):
    """The body of ``POST /v1/panels`` as a validated :class:`~defectfix.service.schemas.PanelCreate`.

    Decoding and validation run off the event loop (a large body takes a moment).

    Raises
    ------
    UnsupportedMedia, TooManyDefects, MalformedBody, RequestValidationError
    """
    from fastapi.concurrency import run_in_threadpool

    from .schemas import PanelCreate

    media = _media_type(request)
    if media != "application/json" and not media.endswith("+json"):
        raise UnsupportedMedia(media, "application/json")
    body = await read_body(request, StreamGuard(max_defects))

    def parse():
        try:
            document = decode_json(body)
        except ValueError as exc:
            raise MalformedBody(str(exc)) from None
        try:
            return PanelCreate.model_validate(document)
        except ValidationError as exc:
            raise _validation_error(exc) from None

    return await run_in_threadpool(parse)


async def read_panel_upload(request: Request, max_defects: int):
    """The form of ``POST /v1/panels/upload``: ``(PanelUploadFields, file bytes, filename, media type)``.

    Raises
    ------
    UnsupportedMedia, TooManyDefects, MalformedBody, RequestValidationError
        The last for a missing or repeated part, a file where text belongs, or a field that
        does not match the schema (an unknown field included).
    """
    from .schemas import PanelUploadFields
    from starlette.datastructures import UploadFile

    media = _media_type(request)
    if media != "multipart/form-data":
        raise UnsupportedMedia(media, "multipart/form-data")
    body = await read_body(request, StreamGuard(max_defects))
    form = await parse_multipart(request, body)
    try:
        items = form.multi_items()
        files = [v for k, v in items if k == "defect_map" and isinstance(v, UploadFile)]
        texts = [(k, v) for k, v in items if k != "defect_map"]
        issues = [{"loc": ("body", k), "type": "string_type", "msg": "must be a text field, not a file"}
                  for k, v in texts if not isinstance(v, str)]
        if len(files) != 1 or len(files) != sum(k == "defect_map" for k, _ in items):
            issues.append({"loc": ("body", "defect_map"), "type": "missing",
                           "msg": "exactly one file part named defect_map is required"})
        if len({k for k, _ in texts}) != len(texts):
            issues.append({"loc": ("body",), "type": "duplicate", "msg": "each form field may be given once"})
        if issues:
            raise RequestValidationError(issues)
        try:
            fields = PanelUploadFields.model_validate(dict(texts))
        except ValidationError as exc:
            raise _validation_error(exc) from None
        upload = files[0]
        return fields, await upload.read(), upload.filename, upload.content_type
    finally:
        await form.close()


async def read_small_form(request: Request, limit: int) -> dict[str, str]:
    """An ``application/x-www-form-urlencoded`` body of at most `limit` bytes: first value per name."""
    from urllib.parse import parse_qs

    body = b""
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise HTTPException(413, f"this form is at most {limit} bytes")
    fields = parse_qs(body.decode("utf-8", "replace"), max_num_fields=8)
    return {name: values[0] for name, values in fields.items()}
