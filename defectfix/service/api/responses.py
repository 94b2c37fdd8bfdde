"""The documented error answers of the routes (OpenAPI ``responses``)."""

from ..schemas import ErrorPublic, ValidationErrorPublic

__all__ = ["errors", "READ_ERRORS", "WRITE_ERRORS"]

_DESCRIPTIONS = {
    400: "The body cannot be decoded: not UTF-8 JSON (or NaN, Infinity, a number out of range, nesting too "
         "deep), or broken multipart framing.",
    401: "No API key where one is needed.",
    403: "The API key is unknown or may not do this (or writes are disabled: no write key configured).",
    404: "No such record.",
    409: "The request contradicts a stored record.",
    413: "The request body is over the size limit (max_request_bytes), or lists more defects than a map may "
         "hold (refused while it streams in).",
    415: "The body's content-type is not the one this operation reads.",
    422: "The request or its defect map is invalid; the body names the problem.",
}


def errors(*codes: int) -> dict:
    """``responses`` entries for these status codes, each with its JSON body."""
    return {code: {"model": ErrorPublic | ValidationErrorPublic if code == 422 else ErrorPublic,
                   "description": _DESCRIPTIONS[code]} for code in codes}


READ_ERRORS = errors(401, 403, 422)
WRITE_ERRORS = errors(401, 403, 413, 422)
