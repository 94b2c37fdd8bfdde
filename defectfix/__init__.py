"""defectfix: defect correction for near-eye light field displays.

The public names are imported lazily so that ``import defectfix`` stays cheap (the CLI and the
service import only what a command needs).
"""

from importlib import import_module

__all__ = [
    "DisplayGeometry",
    "build_projection",
    "Projection",
    "RetinalSampling",
    "resample_view",
    "ideal_retina",
    "DefectMap",
    "PupilSpec",
    "parse_pupils",
    "projection_for",
    "correct_panel",
    "compile_correction",
    "CompiledCorrection",
    "errors",
]

__version__ = "0.1.0"

_LOCATION = {
    "DisplayGeometry": "defectfix.optics",
    "build_projection": "defectfix.projection",
    "Projection": "defectfix.projection",
    "RetinalSampling": "defectfix.projection",
    "ideal_retina": "defectfix.projection",
    "resample_view": "defectfix.resample",
    "DefectMap": "defectfix.defects",
    "PupilSpec": "defectfix.pupils",
    "parse_pupils": "defectfix.pupils",
    "projection_for": "defectfix.pupils",
    "correct_panel": "defectfix.pipeline",
    "compile_correction": "defectfix.compiled",
    "CompiledCorrection": "defectfix.compiled",
    "errors": "defectfix.errors",
}


def __getattr__(name):
    if name in _LOCATION:
        module = import_module(_LOCATION[name])
        return module if name == "errors" else getattr(module, name)
    raise AttributeError(f"module 'defectfix' has no attribute {name!r}")
