"""ISO 13406-2 pixel fault classes: defect types, class limits, clusters and classification.

The standard (Table S.1 of the seed) knows three defect types and four classes whose limits are
counts per million pixels, plus limits on clusters of defects within a 5 x 5 pixel block. This
module holds those rules; :meth:`defectfix.defects.DefectMap.classify` applies them to a map.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_array
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..errors import DefectMapError

__all__ = [
    "TYPE_HOT",
    "TYPE_DEAD",
    "TYPE_STUCK",
    "TYPE_NAMES",
    "ISO_CLASSES",
    "WORSE_THAN_IV",
    "ISO_LIMITS_PER_MILLION",
    "CLUSTER_WINDOW",
    "COUNT_KEYS",
    "NO_CHANNEL",
    "allowed_counts",
    "count_clusters",
    "classify_counts",
    "is_int",
    "Classification",
]

TYPE_HOT = 1
"""ISO 13406-2 type 1: all three sub-pixels stuck at 1 ("hot" pixel)."""
TYPE_DEAD = 2
"""ISO 13406-2 type 2: all three sub-pixels stuck at 0 ("dead" pixel)."""
TYPE_STUCK = 3
"""ISO 13406-2 type 3: one sub-pixel stuck at 0 or 1."""

ISO_CLASSES = ("I", "II", "III", "IV")
"""The ISO 13406-2 pixel fault classes, best first."""
WORSE_THAN_IV = "worse than IV"
""":attr:`Classification.iso_class` of a map that satisfies none of :data:`ISO_CLASSES`."""

ISO_LIMITS_PER_MILLION = {
    "I": {"type1": 0, "type2": 0, "type3": 0, "clusters_type12": 0, "clusters_type3": 0},
    "II": {"type1": 2, "type2": 2, "type3": 5, "clusters_type12": 0, "clusters_type3": 2},
    "III": {"type1": 5, "type2": 15, "type3": 50, "clusters_type12": 0, "clusters_type3": 5},
    "IV": {"type1": 50, "type2": 150, "type3": 500, "clusters_type12": 5, "clusters_type3": 50},
}
"""Maximum counts per million pixels, per class (Table S.1 plus the standard's cluster columns).

``clusters_type12`` is "clusters with more than one type 1 or type 2 defect", ``clusters_type3``
"clusters of type 3 defects"; see :meth:`DefectMap.classify` for the cluster definition.
"""

CLUSTER_WINDOW = 5
"""Side in pixels of the square block within which defects form a cluster."""

COUNT_KEYS = ("type1", "type2", "type3", "clusters_type12", "clusters_type3")
_COUNT_LABELS = {
    "type1": "type 1 count",
    "type2": "type 2 count",
    "type3": "type 3 count",
    "clusters_type12": "type 1/2 cluster count",
    "clusters_type3": "type 3 cluster count",
}
TYPE_NAMES = {TYPE_HOT: "hot", TYPE_DEAD: "dead", TYPE_STUCK: "stuck sub-pixel"}
"""Readable name of each defect type."""
NO_CHANNEL = -1
"""Channel / state column value of type 1 and 2 entries (they cover all three sub-pixels)."""


def is_int(value):
    """Whether ``value`` is an integer (Python or NumPy), but not a bool."""
    if type(value) is int:
        return True
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _check_iso_class(iso_class):
    if isinstance(iso_class, str) and iso_class.strip().upper() in ISO_CLASSES:
        return iso_class.strip().upper()
    raise DefectMapError(
        f"unknown ISO 13406-2 class {iso_class!r}: use one of {', '.join(ISO_CLASSES)}"
    )


def allowed_counts(iso_class, pixels):
    """Return the limits of one ISO 13406-2 class scaled to a panel's pixel count.

    Parameters
    ----------
    iso_class : {'I', 'II', 'III', 'IV'}
        The class.
    pixels : int
        Number of pixels of the panel (``width * height``).

    Returns
    -------
    allowed : dict of str to float
        ``limit * pixels / 1e6`` for each of ``type1``, ``type2``, ``type3``,
        ``clusters_type12`` and ``clusters_type3``, not rounded: a count satisfies the class
        when it is ``<=`` this real value.

    Raises
    ------
    DefectMapError
        If `iso_class` is not a class name or `pixels` is not a positive integer.

    Examples
    --------
    >>> allowed_counts("II", 1280 * 720)["type1"]
    1.8432
    """
    name = _check_iso_class(iso_class)
    if not is_int(pixels) or pixels <= 0:
        raise DefectMapError(f"pixels must be a positive integer, got {pixels!r}")
    limits = ISO_LIMITS_PER_MILLION[name]
    return {key: limits[key] * int(pixels) / 1e6 for key in COUNT_KEYS}


@dataclass(frozen=True)
class Classification:
    """Result of :meth:`DefectMap.classify`.

    Attributes
    ----------
    iso_class : {'I', 'II', 'III', 'IV', 'worse than IV'}
        The best class whose every scaled limit the map satisfies.
    counts : dict of str to int
        ``type1``, ``type2``, ``type3``, ``clusters_type12`` and ``clusters_type3``.
    allowed : dict of str to dict of str to float
        For each class name, the limits scaled to the panel (:func:`allowed_counts`).
    reasons : list of str
        One line per count that exceeds its limit, for each class the map fails, e.g.
        ``"class II: type 3 count 12 > allowed 4.61"``. Empty for a class I map.
    pixels : int
        Number of pixels of the panel.
    """

    iso_class: str
    counts: dict
    allowed: dict
    reasons: list
    pixels: int

    def to_dict(self):
        """Return a JSON-serialisable dict of every attribute."""
        return {
            "iso_class": self.iso_class,
            "counts": {key: int(self.counts[key]) for key in COUNT_KEYS},
            "allowed": {
                name: {key: float(value) for key, value in limits.items()}
                for name, limits in self.allowed.items()
            },
            "reasons": list(self.reasons),
            "pixels": int(self.pixels),
        }


def count_clusters(x, y):
    """Number of connected groups of >= 2 points, neighbours when Chebyshev distance <= 4."""
    n = x.size
    if n < 2:
        return 0
    points = np.column_stack([x, y]).astype(np.float64)
    pairs = cKDTree(points).query_pairs(r=CLUSTER_WINDOW - 1, p=np.inf, output_type="ndarray")
    if pairs.size == 0:
        return 0
    graph = coo_array(
        (np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n)
    )
    _, labels = connected_components(graph, directed=False)
    return int(np.count_nonzero(np.bincount(labels) >= 2))


def _format_limit(allowed, count):
    if float(allowed).is_integer():
        return str(int(allowed))
    text = f"{allowed:.2f}"
    if float(text) == count:  # rounding would hide why the count fails
        text = f"{allowed:.6g}"
    return text


def classify_counts(counts, pixels):
    """The ISO 13406-2 class of a panel with these defect and cluster counts.

    Parameters
    ----------
    counts : dict of str to int
        Every key of :data:`COUNT_KEYS`.
    pixels : int
        The panel's pixel count (the limits scale with it).

    Returns
    -------
    Classification
        See :meth:`defectfix.defects.DefectMap.classify`.
    """
    allowed = {name: allowed_counts(name, pixels) for name in ISO_CLASSES}
    reasons = []
    result = WORSE_THAN_IV
    for name in ISO_CLASSES:
        failed = [key for key in COUNT_KEYS if counts[key] > allowed[name][key]]
        if not failed:
            result = name
            break
        reasons.extend(
            f"class {name}: {_COUNT_LABELS[key]} {counts[key]} > allowed "
            f"{_format_limit(allowed[name][key], counts[key])}"
            for key in failed
        )
    return Classification(
        iso_class=result, counts=dict(counts), allowed=allowed, reasons=reasons, pixels=pixels
    )
