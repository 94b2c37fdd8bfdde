"""Old import path of the ONNX export and bundle writer, now :mod:`defectfix.deploy`.

Kept while ``defectfix.commands`` imports it; new code imports from :mod:`defectfix.deploy`.
"""

from .deploy.bundle import ExportResult, defects_sha256, export_sart, geometry_sha256, write_bundle
from .deploy.onnx_graph import (
    DEFAULT_OPSET,
    EXTERNAL_DATA_THRESHOLD_BYTES,
    METADATA_PREFIX,
    ONNX_TARGET_KINDS,
    ExportError,
    GatherLayout,
    gather_layout,
    projection_model,
    sart_model,
    save_model,
)

__all__ = [
    "DEFAULT_OPSET",
    "EXTERNAL_DATA_THRESHOLD_BYTES",
    "METADATA_PREFIX",
    "ONNX_TARGET_KINDS",
    "ExportError",
    "ExportResult",
    "GatherLayout",
    "gather_layout",
    "sart_model",
    "projection_model",
    "save_model",
    "export_sart",
    "write_bundle",
    "geometry_sha256",
    "defects_sha256",
]
