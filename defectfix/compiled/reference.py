"""The C reference decoder of the firmware table from Python (for tests and the benchmark).

``defectfix/compiled/_decoder/dfc.c`` is what a driver would run: decode a ``.dfc`` table once,
then apply it per frame in integers or float32. The setup command builds it with its CPython
binding (``_dfc``) where a C compiler and libzstd's headers are found; :func:`unavailable_reason`
says why not otherwise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import CompiledCorrectionError

__all__ = ["ReferenceDecoder", "unavailable_reason"]


def _module():
    try:
        from ._decoder import _dfc
    except ImportError:
        return None
    return _dfc


def unavailable_reason() -> str | None:
    """None when the reference decoder is built, else what is missing and how to build it."""
    if _module() is not None:
        return None
    return ("the C reference decoder (defectfix.compiled._decoder._dfc) is not built: it needs a C compiler "
            "and libzstd's headers (Debian: apt-get install libzstd-dev), then pip install -e .")


class ReferenceDecoder:
    """A ``.dfc`` table decoded by ``dfc.c``.

    Parameters
    ----------
    source : path or bytes
        The table file (read by the C code itself) or its bytes.

    Raises
    ------
    CompiledCorrectionError
        When the decoder is not built, or refuses the table (the C decoder's one-line reason).
    """

    def __init__(self, source):
        module = _module()
        if module is None:
            raise CompiledCorrectionError(unavailable_reason())
        try:
            if isinstance(source, (bytes, bytearray, memoryview)):
                self._table = module.decode(bytes(source))
            else:
                self._table = module.load_file(str(Path(source)))
        except ValueError as exc:
            raise CompiledCorrectionError(f"the reference decoder refuses the table: {exc}") from None
        self._module = module
        self.info = module.info(self._table)
        self.panel_shape = (self.info["height"], self.info["width"])

    def _frame(self, frame, dtype) -> np.ndarray:
        H, W = self.panel_shape
        array = np.ascontiguousarray(frame, dtype=dtype)
        if array.shape != (H, W, 3):
            raise CompiledCorrectionError(f"the table is for a {W} x {H} panel: the frame must have shape "
                                          f"{(H, W, 3)}, got {array.shape}")
        return array

    def apply_fixed(self, frame) -> np.ndarray:
        """``dfc_apply_fixed`` of a uint16 (H, W, 3) frame of codes -> uint16 (H, W, 3)."""
        source = self._frame(frame, np.uint16)
        out = np.empty_like(source)
        self._module.apply_fixed(self._table, source, out)
        return out

    def apply_float(self, frame) -> np.ndarray:
        """``dfc_apply_float`` of a float32 (H, W, 3) frame in [0, 1] -> float32 (H, W, 3)."""
        source = self._frame(frame, np.float32)
        out = np.empty_like(source)
        self._module.apply_float(self._table, source, out)
        return out
