"""ISO 13406-2 pixel defect maps: the model, ISO classification, simulation and file formats.

=====================  ======================================================================
:mod:`.model`          :class:`Defect`, :class:`DefectMap` (validation, arrays, the entry points)
:mod:`.iso`            defect types, class limits, clusters, :class:`Classification`
:mod:`.simulate`       seeded random maps (:meth:`DefectMap.simulate`)
:mod:`.io`             JSON, CSV and PNG files (:meth:`DefectMap.read`, :meth:`DefectMap.write`)
=====================  ======================================================================

Every public name is importable from ``defectfix.defects``.
"""

from .iso import (
    CLUSTER_WINDOW,
    ISO_CLASSES,
    ISO_LIMITS_PER_MILLION,
    TYPE_DEAD,
    TYPE_HOT,
    TYPE_STUCK,
    WORSE_THAN_IV,
    Classification,
    allowed_counts,
)
from .model import MAX_PANEL_SIDE, Defect, DefectMap

__all__ = [
    "TYPE_HOT",
    "TYPE_DEAD",
    "TYPE_STUCK",
    "ISO_CLASSES",
    "WORSE_THAN_IV",
    "ISO_LIMITS_PER_MILLION",
    "CLUSTER_WINDOW",
    "MAX_PANEL_SIDE",
    "allowed_counts",
    "Defect",
    "Classification",
    "DefectMap",
]
