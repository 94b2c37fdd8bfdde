"""Errors of the service's storage layer, each with the HTTP status it becomes.

Bad input in general is :class:`defectfix.errors.DefectfixError` (422 with a JSON body naming
the problem); these add what only a stored record can make wrong.
"""

from ..errors import DefectfixError

__all__ = ["NotFoundError", "ConflictError", "status_code_of"]


class NotFoundError(LookupError):
    """No record with that id (404)."""

    status_code = 404


class ConflictError(DefectfixError):
    """The request contradicts a stored record, e.g. the same serial and map under another lot (409)."""

    status_code = 409


def status_code_of(error: Exception) -> int:
    return getattr(error, "status_code", 422)
