"""Named display geometries a panel can be registered with.

Built in: 'prototype' (the seed's 1280 x 720 panel) and 'small' (the same optics on a coarse
160 x 90 panel, for tests and demonstrations); more from TOML files named in
``Settings.geometry_files``.
"""

from __future__ import annotations

from ..errors import GeometryError
from ..optics import DisplayGeometry

__all__ = ["builtin_geometries", "GeometryRegistry"]


def builtin_geometries() -> dict[str, DisplayGeometry]:
    prototype = DisplayGeometry.prototype()
    return {
        "prototype": prototype,
        "small": prototype.replace(display_width_px=160, display_height_px=90, name="small"),
    }


class GeometryRegistry:
    """Geometry by name; unknown names raise :class:`GeometryError` listing the known ones."""

    def __init__(self, files: dict | None = None):
        self._geometries = builtin_geometries()
        for name, path in (files or {}).items():
            self._geometries[name] = DisplayGeometry.from_file(path).replace(name=name)

    def names(self) -> list[str]:
        return sorted(self._geometries)

    def get(self, name: str) -> DisplayGeometry:
        try:
            return self._geometries[name]
        except KeyError:
            raise GeometryError(f"unknown geometry {name!r}; known: {', '.join(self.names())}") from None

    def items(self):
        return sorted(self._geometries.items())
