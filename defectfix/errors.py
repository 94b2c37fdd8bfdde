"""Named exceptions for bad input.

Every error a user can cause derives from :class:`DefectfixError`; the CLI turns it into one
line on stderr and exit code 2, the service into a 4xx JSON body.
"""

__all__ = [
    "DefectfixError",
    "GeometryError",
    "DefectMapError",
    "ImageError",
    "ProjectionError",
    "GazeTraceError",
    "CompiledCorrectionError",
]


class DefectfixError(ValueError):
    """Base class of every error caused by bad input."""


class GeometryError(DefectfixError):
    """A display geometry is physically impossible or malformed."""


class DefectMapError(DefectfixError):
    """A defect map is malformed, out of range or does not fit the panel."""


class ImageError(DefectfixError):
    """An image has the wrong shape, dtype or cannot be read."""


class ProjectionError(DefectfixError):
    """A projection request (pupil, retinal sampling, accommodation) is invalid."""


class GazeTraceError(DefectfixError):
    """A gaze trace is malformed (header, columns, numbers, time order) or cannot be read."""


class CompiledCorrectionError(DefectfixError):
    """A compiled correction cannot be built, read or applied as asked."""
