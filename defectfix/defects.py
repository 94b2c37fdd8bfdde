"""ISO 13406-2 pixel defect maps: model, classification, simulation and file formats.

A :class:`DefectMap` lists the defective pixels of a ``width`` x ``height`` panel. Pixel
``(x, y)`` is column ``x`` (0 .. W-1) of row ``y`` (0 .. H-1, row 0 at the top); channels 0, 1,
2 are R, G, B. ISO 13406-2 (Table S.1 of the seed) knows three defect types:

* type 1, "hot": all three sub-pixels of a pixel stuck at 1;
* type 2, "dead": all three sub-pixels stuck at 0;
* type 3, "stuck": one sub-pixel (one channel) stuck at 0 or 1.

The solver sees a defect map as two arrays of shape ``(H, W, 3)``: a boolean fixed mask and the
float32 values the fixed sub-pixels are stuck at (eq. S.4's ``D m = d``); see
:attr:`DefectMap.fixed_mask` and :attr:`DefectMap.fixed_values`.

Files: JSON (``.json``), CSV (``.csv``) and an 8-bit RGB PNG mask (``.png``: 128 good, 0 stuck
off, 255 stuck on); see :meth:`DefectMap.read` and :meth:`DefectMap.write`.
"""

from __future__ import annotations

import csv
import io
import json
import math
import numbers
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.sparse import coo_array
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from defectfix.errors import DefectMapError

__all__ = [
    "TYPE_HOT",
    "TYPE_DEAD",
    "TYPE_STUCK",
    "ISO_CLASSES",
    "WORSE_THAN_IV",
    "ISO_LIMITS_PER_MILLION",
    "CLUSTER_WINDOW",
    "allowed_counts",
    "Defect",
    "Classification",
    "DefectMap",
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

_COUNT_KEYS = ("type1", "type2", "type3", "clusters_type12", "clusters_type3")
_COUNT_LABELS = {
    "type1": "type 1 count",
    "type2": "type 2 count",
    "type3": "type 3 count",
    "clusters_type12": "type 1/2 cluster count",
    "clusters_type3": "type 3 cluster count",
}
_CHANNEL_LETTERS = ("r", "g", "b")
_TYPE_NAMES = {TYPE_HOT: "hot", TYPE_DEAD: "dead", TYPE_STUCK: "stuck sub-pixel"}
_IMPLIED_STATE = {TYPE_HOT: 1, TYPE_DEAD: 0}
_FORMATS = ("json", "csv", "png")
_JSON_FORMAT_NAME = "defectfix-defect-map"
_JSON_VERSION = 1
_CSV_HEADER = ("x", "y", "type", "channel", "state")
_PNG_GOOD, _PNG_OFF, _PNG_ON = 128, 0, 255
_NO_CHANNEL = -1  # channel / state column value of type 1 and 2 entries


# --------------------------------------------------------------------------------------------
# Limits
# --------------------------------------------------------------------------------------------


def _check_iso_class(iso_class):
    if isinstance(iso_class, str) and iso_class.strip().upper() in ISO_CLASSES:
        return iso_class.strip().upper()
    raise DefectMapError(
        f"unknown ISO 13406-2 class {iso_class!r}: use one of {', '.join(ISO_CLASSES)}"
    )


def _is_int(value):
    if type(value) is int:
        return True
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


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
    if not _is_int(pixels) or pixels <= 0:
        raise DefectMapError(f"pixels must be a positive integer, got {pixels!r}")
    limits = ISO_LIMITS_PER_MILLION[name]
    return {key: limits[key] * int(pixels) / 1e6 for key in _COUNT_KEYS}


# --------------------------------------------------------------------------------------------
# Defect and Classification records
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Defect:
    """One ISO 13406-2 defect.

    Parameters
    ----------
    x, y : int
        Pixel column (0 .. W-1) and row (0 .. H-1, row 0 at the top).
    type : {1, 2, 3}
        1 hot (all sub-pixels stuck at 1), 2 dead (all stuck at 0), 3 one stuck sub-pixel.
    channel : {0, 1, 2} or None
        The stuck sub-pixel (0 R, 1 G, 2 B) of a type 3 defect; None for types 1 and 2.
    state : {0, 1} or None
        The value a type 3 sub-pixel is stuck at; None for types 1 and 2 (implied 1 and 0).

    Notes
    -----
    A `Defect` is a plain record; :class:`DefectMap` validates it against the panel and
    normalises it (channel letters ``'r'``, ``'g'``, ``'b'`` to 0, 1, 2; an implied state of a
    type 1 or 2 defect to None).
    """

    x: int
    y: int
    type: int
    channel: int | None = None
    state: int | None = None

    @classmethod
    def hot(cls, x, y):
        """Return a type 1 (hot pixel) defect at ``(x, y)``."""
        return cls(x, y, TYPE_HOT)

    @classmethod
    def dead(cls, x, y):
        """Return a type 2 (dead pixel) defect at ``(x, y)``."""
        return cls(x, y, TYPE_DEAD)

    @classmethod
    def stuck(cls, x, y, channel, state):
        """Return a type 3 defect: sub-pixel `channel` of ``(x, y)`` stuck at `state`."""
        return cls(x, y, TYPE_STUCK, channel, state)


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
            "counts": {key: int(self.counts[key]) for key in _COUNT_KEYS},
            "allowed": {
                name: {key: float(value) for key, value in limits.items()}
                for name, limits in self.allowed.items()
            },
            "reasons": list(self.reasons),
            "pixels": int(self.pixels),
        }


# --------------------------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------------------------


def _entry_error(index, message):
    """A DefectMapError about entry `index`; readers use ``defect_index`` to add a location."""
    error = DefectMapError(f"defect #{index}: {message}")
    error.defect_index = index
    return error


def _check_size(width, height):
    for name, value in (("width", width), ("height", height)):
        if not _is_int(value) or value <= 0:
            raise DefectMapError(f"{name} must be a positive integer, got {value!r}")
    return int(width), int(height)


def _parse_channel(value):
    """Channel as 0..2 from an int or a letter; None when it is not one."""
    if isinstance(value, str):
        letter = value.strip().lower()
        if letter in _CHANNEL_LETTERS:
            return _CHANNEL_LETTERS.index(letter)
        if letter in ("0", "1", "2"):
            return int(letter)
        return None
    if _is_int(value) and 0 <= value <= 2:
        return int(value)
    return None


def _is_canonical(defect, width, height):
    """Fast check that `defect` is a valid Defect already in normal form (plain ints)."""
    if type(defect) is not Defect:
        return False
    x, y, kind, channel, state = defect.x, defect.y, defect.type, defect.channel, defect.state
    if not (type(x) is int and type(y) is int and type(kind) is int
            and 0 <= x < width and 0 <= y < height):
        return False
    if kind == TYPE_STUCK:
        return type(channel) is int and 0 <= channel <= 2 and type(state) is int and 0 <= state <= 1
    return (kind == TYPE_HOT or kind == TYPE_DEAD) and channel is None and state is None


def _normalise_defect(index, defect, width, height):
    """Validate one entry against the panel; return ``(x, y, type, channel, state)``."""
    if not isinstance(defect, Defect):
        raise _entry_error(index, f"expected a Defect, got {type(defect).__name__}")
    values = {}
    for name in ("x", "y", "type"):
        value = getattr(defect, name)
        if not _is_int(value):
            raise _entry_error(
                index, f"{name} must be an integer, got {value!r} ({type(value).__name__})"
            )
        values[name] = int(value)
    x, y, kind = values["x"], values["y"], values["type"]
    if not 0 <= x < width:
        raise _entry_error(
            index, f"x={x} out of range 0..{width - 1} for a {width} x {height} panel"
        )
    if not 0 <= y < height:
        raise _entry_error(
            index, f"y={y} out of range 0..{height - 1} for a {width} x {height} panel"
        )
    if kind not in _TYPE_NAMES:
        raise _entry_error(
            index,
            f"type={kind!r} is not an ISO 13406-2 defect type "
            "(1 hot, 2 dead, 3 stuck sub-pixel)",
        )
    if kind == TYPE_STUCK:
        channel = _parse_channel(defect.channel)
        if channel is None:
            raise _entry_error(
                index,
                f"channel={defect.channel!r} is not a channel: a type 3 defect needs "
                "0, 1, 2 or 'r', 'g', 'b'",
            )
        state = defect.state
        if not _is_int(state) or state not in (0, 1):
            raise _entry_error(
                index,
                f"state={state!r} is not a state: a type 3 defect needs 0 (stuck off) "
                "or 1 (stuck on)",
            )
        return x, y, kind, channel, int(state)
    if defect.channel is not None:
        raise _entry_error(
            index,
            f"channel={defect.channel!r} given for a type {kind} ({_TYPE_NAMES[kind]}) "
            "defect, which covers all three channels: use None",
        )
    implied = _IMPLIED_STATE[kind]
    if defect.state is not None and not (_is_int(defect.state) and defect.state == implied):
        raise _entry_error(
            index,
            f"state={defect.state!r} contradicts type {kind} ({_TYPE_NAMES[kind]} pixels "
            f"are stuck at {implied}): use None",
        )
    return x, y, kind, None, None


def _channel_name(channel):
    return _CHANNEL_LETTERS[channel]


def _check_duplicates(x, y, kind, channel, width):
    """Raise for the first entry (in input order) whose sub-pixel an earlier entry holds."""
    n = x.size
    if n < 2:
        return
    covers = np.where(kind == TYPE_STUCK, 1, 3)
    entry = np.repeat(np.arange(n), covers)
    offsets = np.arange(entry.size) - np.repeat(np.cumsum(covers) - covers, covers)
    sub = np.where(kind[entry] == TYPE_STUCK, channel[entry], offsets)
    key = (y[entry].astype(np.int64) * width + x[entry]) * 3 + sub
    order = np.argsort(key, kind="stable")
    key_sorted, entry_sorted = key[order], entry[order]
    repeat = np.flatnonzero(key_sorted[1:] == key_sorted[:-1]) + 1
    repeat = repeat[entry_sorted[repeat] != entry_sorted[repeat - 1]]
    if repeat.size == 0:
        return
    position = repeat[np.argmin(entry_sorted[repeat])]
    later = int(entry_sorted[position])
    start = int(np.searchsorted(key_sorted, key_sorted[position], side="left"))
    earlier = int(entry_sorted[start])
    pixel, sub_pixel = divmod(int(key_sorted[position]), 3)
    py, px = divmod(pixel, width)
    raise _entry_error(
        later,
        f"sub-pixel x={px}, y={py}, channel {_channel_name(sub_pixel)} is already taken by "
        f"defect #{earlier} (type {int(kind[earlier])}); a type 1 or 2 defect covers all "
        "three sub-pixels of its pixel",
    )


def _count_clusters(x, y):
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


# --------------------------------------------------------------------------------------------
# DefectMap
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, repr=False)
class DefectMap:
    """The ISO 13406-2 defects of one ``width`` x ``height`` panel.

    Parameters
    ----------
    width, height : int
        Panel size in pixels (W columns, H rows).
    defects : sequence of Defect
        The defects; stored as a tuple in raster order (by ``y``, ``x``, then ``channel``), so
        two maps with the same defects compare equal whatever order they were given in.

    Raises
    ------
    DefectMapError
        If the size is not positive, or an entry is out of range, of an unknown type, has a
        bad channel or state, or takes a sub-pixel an earlier entry already holds (a type 1 or
        2 defect holds all three). The message names the entry's index in the input, e.g.
        ``"defect #17: x=1280 out of range 0..1279 for a 1280 x 720 panel"``.

    See Also
    --------
    DefectMap.simulate, DefectMap.from_arrays, DefectMap.read

    Examples
    --------
    >>> dm = DefectMap(1000, 1000, [Defect.hot(10, 20), Defect.stuck(500, 3, "g", 0)])
    >>> dm.counts()
    {'type1': 1, 'type2': 0, 'type3': 1}
    >>> dm.classify().iso_class
    'II'
    >>> dm.fixed_mask.shape
    (1000, 1000, 3)
    """

    width: int
    height: int
    defects: tuple = field(default=())

    def __post_init__(self):
        width, height = _check_size(self.width, self.height)
        try:
            entries = list(self.defects)
        except TypeError:
            raise DefectMapError(
                f"defects must be a sequence of Defect, got {type(self.defects).__name__}"
            ) from None
        canonical = [_is_canonical(d, width, height) for d in entries]
        rows = [
            (d.x, d.y, d.type, d.channel, d.state) if ok else _normalise_defect(i, d, width, height)
            for i, (d, ok) in enumerate(zip(entries, canonical))
        ]
        n = len(rows)
        x = np.fromiter((r[0] for r in rows), dtype=np.int64, count=n)
        y = np.fromiter((r[1] for r in rows), dtype=np.int64, count=n)
        kind = np.fromiter((r[2] for r in rows), dtype=np.int64, count=n)
        channel = np.fromiter(
            (_NO_CHANNEL if r[3] is None else r[3] for r in rows), dtype=np.int64, count=n
        )
        state = np.fromiter(
            (_NO_CHANNEL if r[4] is None else r[4] for r in rows), dtype=np.int64, count=n
        )
        _check_duplicates(x, y, kind, channel, width)
        order = np.lexsort((channel, x, y))
        normalised = tuple(
            entries[i] if canonical[i] else Defect(*rows[i])
            for i in order.tolist()
        )
        columns = {
            "x": x[order], "y": y[order], "type": kind[order],
            "channel": channel[order], "state": state[order],
        }
        for array in columns.values():
            array.setflags(write=False)
        object.__setattr__(self, "width", width)
        object.__setattr__(self, "height", height)
        object.__setattr__(self, "defects", normalised)
        object.__setattr__(self, "_columns", columns)

    def __repr__(self):
        counts = self.counts()
        return (
            f"DefectMap(width={self.width}, height={self.height}, defects=<{len(self.defects)}: "
            f"{counts['type1']} type 1, {counts['type2']} type 2, {counts['type3']} type 3>)"
        )

    # ---- arrays -----------------------------------------------------------------------------

    def _arrays(self):
        cached = self.__dict__.get("_array_cache")
        if cached is None:
            c = self._columns
            mask = np.zeros((self.height, self.width, 3), dtype=bool)
            values = np.zeros((self.height, self.width, 3), dtype=np.float32)
            whole = c["type"] != TYPE_STUCK
            wy, wx = c["y"][whole], c["x"][whole]
            mask[wy, wx, :] = True
            values[wy, wx, :] = (c["type"][whole] == TYPE_HOT)[:, None]
            sub = ~whole
            sy, sx, sc = c["y"][sub], c["x"][sub], c["channel"][sub]
            mask[sy, sx, sc] = True
            values[sy, sx, sc] = c["state"][sub]
            mask.setflags(write=False)
            values.setflags(write=False)
            cached = (mask, values)
            object.__setattr__(self, "_array_cache", cached)
        return cached

    @property
    def fixed_mask(self):
        """ndarray of bool, shape (H, W, 3): True where a sub-pixel is stuck.

        A new (writeable) array on every access; eq. S.4's ``D`` selects these sub-pixels.
        """
        return self._arrays()[0].copy()

    @property
    def fixed_values(self):
        """ndarray of float32, shape (H, W, 3): the stuck sub-pixels' values, 0 elsewhere.

        Type 1 gives 1 on all three channels, type 2 gives 0, type 3 its `state` on its
        channel: eq. S.4's ``d``. A new (writeable) array on every access.
        """
        return self._arrays()[1].copy()

    # ---- counts and classification ----------------------------------------------------------

    def counts(self):
        """Return the number of defects of each type.

        Returns
        -------
        counts : dict of str to int
            Keys ``type1``, ``type2``, ``type3``.
        """
        kind = self._columns["type"]
        return {
            "type1": int(np.count_nonzero(kind == TYPE_HOT)),
            "type2": int(np.count_nonzero(kind == TYPE_DEAD)),
            "type3": int(np.count_nonzero(kind == TYPE_STUCK)),
        }

    def cluster_counts(self):
        """Return the number of type 1/2 clusters and of type 3 clusters.

        Returns
        -------
        counts : dict of str to int
            Keys ``clusters_type12`` and ``clusters_type3``; see :meth:`classify`, Notes.
        """
        c = self._columns
        whole = c["type"] != TYPE_STUCK
        return {
            "clusters_type12": _count_clusters(c["x"][whole], c["y"][whole]),
            "clusters_type3": _count_clusters(c["x"][~whole], c["y"][~whole]),
        }

    def classify(self):
        """Classify the map by ISO 13406-2 pixel fault class.

        Returns
        -------
        classification : Classification
            The best satisfied class, the counts, the scaled limits of every class and the
            reasons each better class failed.

        Notes
        -----
        Class k's limits scale with the panel: ``allowed = limit * W * H / 1e6`` (not
        rounded). The map satisfies class k when every count is ``<= allowed``; its class is
        the best satisfied class, else ``'worse than IV'``. The limits grow from I to IV in
        every column, so a map that satisfies a class satisfies every worse one.

        The standard counts defects "within a 5 x 5 pixel block". Here two defects are
        neighbours when ``|dx| <= 4`` and ``|dy| <= 4`` (both fit in one 5 x 5 window), and a
        cluster is a connected group of two or more defects under that relation (a chain of
        defects 4 pixels apart is one cluster however long it is):

        * ``clusters_type12`` counts the clusters formed among type 1 and type 2 defects
          only ("clusters with more than one type 1 or type 2 defect");
        * ``clusters_type3`` counts the clusters formed among type 3 defects only; two stuck
          sub-pixels of one pixel are a cluster.

        A type 3 defect next to a type 1 or 2 defect forms no cluster. The neighbour pairs
        come from a k-d tree query in the Chebyshev metric, the groups from the connected
        components of that graph, so 10^5 defects classify in a fraction of a second.

        Because clusters are connected groups, a defect that bridges two clusters lowers the
        cluster count by one. On a panel where some cluster allowance is at least 1 (class IV
        type 3 clusters: from 20,000 pixels up) adding a defect can therefore, rarely, improve
        the class; below that the class never improves when a defect is added.

        Examples
        --------
        >>> dm = DefectMap(1000, 1000, [Defect.dead(100, 100), Defect.dead(104, 104)])
        >>> result = dm.classify()
        >>> result.iso_class, result.counts["clusters_type12"]
        ('IV', 1)
        >>> result.reasons[2]
        'class II: type 1/2 cluster count 1 > allowed 0'
        """
        pixels = self.width * self.height
        counts = {**self.counts(), **self.cluster_counts()}
        allowed = {name: allowed_counts(name, pixels) for name in ISO_CLASSES}
        reasons = []
        result = WORSE_THAN_IV
        for name in ISO_CLASSES:
            failed = [key for key in _COUNT_KEYS if counts[key] > allowed[name][key]]
            if not failed:
                result = name
                break
            reasons.extend(
                f"class {name}: {_COUNT_LABELS[key]} {counts[key]} > allowed "
                f"{_format_limit(allowed[name][key], counts[key])}"
                for key in failed
            )
        return Classification(
            iso_class=result, counts=counts, allowed=allowed, reasons=reasons, pixels=pixels
        )

    # ---- construction -----------------------------------------------------------------------

    @classmethod
    def _from_columns(cls, width, height, x, y, kind, channel, state):
        """Build a map from integer columns (channel/state ignored where kind != 3)."""
        x, y, kind = (np.asarray(a).tolist() for a in (x, y, kind))
        channel, state = np.asarray(channel).tolist(), np.asarray(state).tolist()
        defects = [
            Defect(xi, yi, ti, ci, si) if ti == TYPE_STUCK else Defect(xi, yi, ti)
            for xi, yi, ti, ci, si in zip(x, y, kind, channel, state)
        ]
        return cls(width, height, defects)

    @classmethod
    def simulate(cls, width, height, *, iso_class=None, density_multiplier=None, seed=0,
                 clusters=0):
        """Simulate a random defect map.

        Parameters
        ----------
        width, height : int
            Panel size in pixels.
        iso_class : {'I', 'II', 'III', 'IV'}, optional
            Simulate the most defects this class allows: ``floor(allowed)`` of each type
            (:func:`allowed_counts`), every defect more than 4 pixels (Chebyshev) from every
            other, so the map has no clusters and classifies as exactly this class whenever
            some type's ``floor(allowed)`` is > 0 (as class I otherwise).
        density_multiplier : float, optional
            Simulate ``round(limit_IV * density_multiplier * W * H / 1e6)`` defects of each
            type, where ``limit_IV`` is the class IV density: 10 gives 500 / 1,500 / 5,000 per
            million pixels (the seed's Figure S.13), 100 gives Figure S.14's densities.
            Positions are drawn uniformly without replacement, one defect per pixel, so
            clusters form as chance has it.
        seed : int or numpy.random.Generator, optional
            Seed of ``numpy.random.default_rng``; the same arguments give the same map.
        clusters : int, optional
            Add this many extra clusters, each a pair of defects of one type within one 5 x 5
            window, the type drawn with the class IV proportions (50 : 150 : 500). With
            `iso_class` each pair lies more than 4 pixels from every other defect, so the map
            has exactly `clusters` clusters; with `density_multiplier` a pair may touch
            other defects.

        Returns
        -------
        defect_map : DefectMap

        Raises
        ------
        DefectMapError
            If not exactly one of `iso_class` and `density_multiplier` is given, either is
            invalid, `clusters` is negative, or the defects do not fit on the panel.

        Notes
        -----
        Type 3 defects get a uniform channel (R, G, B) and a uniform state (0, 1). With
        `iso_class`, positions come from random sequential placement: uniform candidates
        are accepted when no earlier defect lies within 4 pixels.

        Examples
        --------
        >>> dm = DefectMap.simulate(1280, 720, density_multiplier=10, seed=1)
        >>> dm.counts()
        {'type1': 461, 'type2': 1382, 'type3': 4608}
        >>> DefectMap.simulate(1280, 720, iso_class="III").classify().iso_class
        'III'
        """
        width, height = _check_size(width, height)
        if (iso_class is None) == (density_multiplier is None):
            raise DefectMapError(
                "give exactly one of iso_class and density_multiplier, got "
                f"iso_class={iso_class!r}, density_multiplier={density_multiplier!r}"
            )
        if not _is_int(clusters) or clusters < 0:
            raise DefectMapError(f"clusters must be a non-negative integer, got {clusters!r}")
        pixels = width * height
        rng = np.random.default_rng(seed)
        if iso_class is not None:
            allowed = allowed_counts(iso_class, pixels)
            wanted = [math.floor(allowed[key]) for key in ("type1", "type2", "type3")]
        else:
            try:
                multiplier = float(density_multiplier)
            except (TypeError, ValueError):
                multiplier = math.nan
            if isinstance(density_multiplier, bool) or not (
                math.isfinite(multiplier) and multiplier >= 0
            ):
                raise DefectMapError(
                    "density_multiplier must be a finite number >= 0, "
                    f"got {density_multiplier!r}"
                )
            limits = ISO_LIMITS_PER_MILLION["IV"]
            wanted = [
                round(limits[key] * multiplier * pixels / 1e6)
                for key in ("type1", "type2", "type3")
            ]
        total = sum(wanted)
        if total + 2 * clusters > pixels:
            raise DefectMapError(
                f"{total + 2 * clusters} defects do not fit on a {width} x {height} panel "
                f"({pixels} pixels)"
            )
        isolate = iso_class is not None
        if isolate:
            blocked = np.zeros((height, width), dtype=bool)
            flat = _place_isolated(rng, width, height, total, blocked)
        else:
            flat = rng.choice(pixels, size=total, replace=False)
            blocked = np.zeros((height, width), dtype=bool)
            blocked.flat[flat] = True
        kind = np.repeat(np.array([TYPE_HOT, TYPE_DEAD, TYPE_STUCK]), wanted)
        channel = np.full(total, _NO_CHANNEL, dtype=np.int64)
        state = np.full(total, _NO_CHANNEL, dtype=np.int64)
        n3 = wanted[2]
        channel[total - n3:] = rng.integers(0, 3, size=n3)
        state[total - n3:] = rng.integers(0, 2, size=n3)
        if clusters:
            pair_flat = _place_pairs(rng, width, height, clusters, blocked, isolate=isolate)
            class_iv = ISO_LIMITS_PER_MILLION["IV"]
            weights = np.array([class_iv["type1"], class_iv["type2"], class_iv["type3"]], float)
            pair_kind = rng.choice([TYPE_HOT, TYPE_DEAD, TYPE_STUCK], size=clusters,
                                   p=weights / weights.sum())
            pair_kind = np.repeat(pair_kind, 2)
            pair_channel = rng.integers(0, 3, size=2 * clusters)
            pair_state = rng.integers(0, 2, size=2 * clusters)
            flat = np.concatenate([flat, pair_flat])
            kind = np.concatenate([kind, pair_kind])
            channel = np.concatenate([channel, pair_channel])
            state = np.concatenate([state, pair_state])
        y, x = np.divmod(np.asarray(flat, dtype=np.int64), width)
        return cls._from_columns(width, height, x, y, kind, channel, state)

    @classmethod
    def from_arrays(cls, fixed_mask, fixed_values):
        """Build a map from a fixed mask and fixed values (the inverse of the arrays).

        Parameters
        ----------
        fixed_mask : array_like of bool, shape (H, W, 3)
            True where a sub-pixel is stuck (0/1 integers are accepted).
        fixed_values : array_like of float, shape (H, W, 3)
            The stuck values, exactly 0 or 1 where `fixed_mask` is True; ignored elsewhere.

        Returns
        -------
        defect_map : DefectMap
            A pixel with all three sub-pixels stuck at 1 is type 1, at 0 type 2; every other
            stuck sub-pixel (one channel, or two, or three of mixed values) is a type 3 entry.

        Raises
        ------
        DefectMapError
            If the shapes are not (H, W, 3) alike, the mask is not boolean, or a fixed value
            is not 0 or 1.

        Notes
        -----
        Three type 3 defects on one pixel, all stuck at 1 (or all at 0), read back as one
        type 1 (type 2) defect: the arrays cannot tell them apart.
        """
        mask = np.asarray(fixed_mask)
        values = np.asarray(fixed_values)
        if mask.ndim != 3 or mask.shape[2] != 3 or mask.shape[0] == 0 or mask.shape[1] == 0:
            raise DefectMapError(f"fixed_mask must have shape (H, W, 3), got {mask.shape}")
        if values.shape != mask.shape:
            raise DefectMapError(
                f"fixed_values has shape {values.shape} but fixed_mask has {mask.shape}"
            )
        if mask.dtype != bool:
            if mask.dtype.kind not in "biuf" or not np.isin(mask, (0, 1)).all():
                raise DefectMapError(
                    f"fixed_mask must be boolean (or 0/1), got dtype {mask.dtype} with other "
                    "values"
                )
            mask = mask.astype(bool)
        if values.dtype.kind not in "biuf":
            raise DefectMapError(f"fixed_values must be numeric, got dtype {values.dtype}")
        values = values.astype(np.float64)
        bad = mask & (values != 0) & (values != 1)
        if bad.any():
            y, x, c = (int(i) for i in np.argwhere(bad)[0])
            raise DefectMapError(
                f"fixed value {float(values[y, x, c])!r} at x={x}, y={y}, channel "
                f"{_channel_name(c)} is neither 0 (stuck off) nor 1 (stuck on)"
            )
        height, width = mask.shape[:2]
        full = mask.all(axis=2)
        hot = full & (values == 1).all(axis=2)
        dead = full & (values == 0).all(axis=2)
        single = mask & ~(hot | dead)[..., None]
        hy, hx = np.nonzero(hot)
        dy, dx = np.nonzero(dead)
        sy, sx, sc = np.nonzero(single)
        ss = values[sy, sx, sc].astype(np.int64)
        none_h = np.full(hx.size, _NO_CHANNEL)
        none_d = np.full(dx.size, _NO_CHANNEL)
        return cls._from_columns(
            width, height,
            np.concatenate([hx, dx, sx]),
            np.concatenate([hy, dy, sy]),
            np.concatenate([np.full(hx.size, TYPE_HOT), np.full(dx.size, TYPE_DEAD),
                            np.full(sx.size, TYPE_STUCK)]),
            np.concatenate([none_h, none_d, sc]),
            np.concatenate([none_h, none_d, ss]),
        )

    # ---- JSON ---------------------------------------------------------------------------------

    def to_json_dict(self):
        """Return the map as a JSON-serialisable dict (the ``.json`` file format).

        Returns
        -------
        data : dict
            ``{"format": "defectfix-defect-map", "version": 1, "width": W, "height": H,
            "defects": [{"x": .., "y": .., "type": ..}, ...]}``; type 3 entries add
            ``"channel": "r" | "g" | "b"`` and ``"state": 0 | 1``.
        """
        entries = []
        for d in self.defects:
            entry = {"x": d.x, "y": d.y, "type": d.type}
            if d.type == TYPE_STUCK:
                entry["channel"] = _channel_name(d.channel)
                entry["state"] = d.state
            entries.append(entry)
        return {
            "format": _JSON_FORMAT_NAME,
            "version": _JSON_VERSION,
            "width": self.width,
            "height": self.height,
            "defects": entries,
        }

    @classmethod
    def from_json_dict(cls, data, *, width=None, height=None):
        """Build a map from the dict :meth:`to_json_dict` returns.

        Parameters
        ----------
        data : dict
            Keys ``width``, ``height``, ``defects`` (each entry ``x``, ``y``, ``type``, and for
            type 3 ``channel`` as 0..2 or ``'r'``, ``'g'``, ``'b'`` and ``state``);
            ``format`` and ``version``, when present, must be ``"defectfix-defect-map"`` and 1.
        width, height : int, optional
            The panel size the caller expects; an error if the data says otherwise.

        Returns
        -------
        defect_map : DefectMap

        Raises
        ------
        DefectMapError
            Naming the missing or mistyped key, or the entry that is out of range.
        """
        if not isinstance(data, dict):
            raise DefectMapError(
                f"a defect map must be a JSON object, got {type(data).__name__}"
            )
        if "format" in data and data["format"] != _JSON_FORMAT_NAME:
            raise DefectMapError(
                f"'format' is {data['format']!r}, expected {_JSON_FORMAT_NAME!r}"
            )
        if "version" in data and data["version"] != _JSON_VERSION:
            raise DefectMapError(
                f"'version' {data['version']!r} is not supported (only {_JSON_VERSION})"
            )
        for key in ("width", "height", "defects"):
            if key not in data:
                raise DefectMapError(f"missing key {key!r}")
        size = {}
        for key in ("width", "height"):
            if not _is_int(data[key]) or data[key] <= 0:
                raise DefectMapError(f"'{key}' must be a positive integer, got {data[key]!r}")
            size[key] = data[key]
        _check_expected_size(size["width"], size["height"], width, height)
        entries = data["defects"]
        if not isinstance(entries, list):
            raise DefectMapError(f"'defects' must be a list, got {type(entries).__name__}")
        defects = []
        for index, entry in enumerate(entries):
            if not isinstance(entry, dict):
                raise _entry_error(index, f"expected an object, got {type(entry).__name__}")
            for key in ("x", "y", "type"):
                if key not in entry:
                    raise _entry_error(index, f"missing key {key!r}")
            kind = entry["type"]
            if kind == TYPE_STUCK:
                for key in ("channel", "state"):
                    if key not in entry:
                        raise _entry_error(index, f"missing key {key!r} of a type 3 defect")
            defects.append(
                Defect(entry["x"], entry["y"], kind, entry.get("channel"), entry.get("state"))
            )
        return cls(size["width"], size["height"], defects)

    # ---- bytes and files --------------------------------------------------------------------

    @classmethod
    def from_bytes(cls, data, fmt, *, width=None, height=None):
        """Parse a defect map from the bytes of a file.

        Parameters
        ----------
        data : bytes or str
            File contents (str only for ``'json'`` and ``'csv'``).
        fmt : {'json', 'csv', 'png'}
            The format.
        width, height : int, optional
            Panel size. CSV: override or supply the file's ``# width=`` / ``# height=``
            lines. JSON and PNG: checked against the file.

        Returns
        -------
        defect_map : DefectMap

        Raises
        ------
        DefectMapError
            If `fmt` is unknown or the data is not a valid defect map of that format.
        """
        return _parse(data, _check_format(fmt), width=width, height=height, source="<bytes>")

    def to_bytes(self, fmt):
        """Return the map encoded as `fmt` (``'json'``, ``'csv'`` or ``'png'``)."""
        fmt = _check_format(fmt)
        if fmt == "json":
            return _json_text(self).encode("utf-8")
        if fmt == "csv":
            return _csv_text(self).encode("utf-8")
        return _png_bytes(self)

    @classmethod
    def read(cls, path, *, width=None, height=None):
        """Read a defect map file, choosing the format by suffix.

        Parameters
        ----------
        path : str or os.PathLike
            A ``.json``, ``.csv`` or ``.png`` file.
        width, height : int, optional
            Panel size. CSV: override or supply the file's ``# width=W`` / ``# height=H``
            comment lines (an error if neither gives a size). JSON and PNG: the file must
            match.

        Returns
        -------
        defect_map : DefectMap

        Raises
        ------
        DefectMapError
            If the suffix is not supported, the file cannot be read, or its content is not a
            valid defect map (the message names the path and the key, line or sub-pixel).

        Notes
        -----
        CSV: a header ``x,y,type,channel,state`` then one row per defect; ``channel`` and
        ``state`` are empty for types 1 and 2; ``channel`` is ``r``, ``g``, ``b`` or 0..2.
        Lines starting with ``#`` are comments; ``# width=1280`` and ``# height=720`` give
        the size.

        PNG: an 8-bit RGB (or RGBA, alpha ignored) image of H rows and W columns; each
        sub-pixel is 128 (good), 0 (stuck off) or 255 (stuck on), read as by
        :meth:`from_arrays`.
        """
        path = Path(path)
        fmt = _format_from_suffix(path)
        try:
            data = path.read_bytes()
        except OSError as error:
            reason = error.strerror or str(error)
            raise DefectMapError(f"cannot read defect map '{path}': {reason}") from None
        return _parse(data, fmt, width=width, height=height, source=str(path))

    def write(self, path):
        """Write the map to `path`, choosing the format by suffix (see :meth:`read`).

        Raises
        ------
        DefectMapError
            If the suffix is not ``.json``, ``.csv`` or ``.png``, or the file cannot be
            written.
        """
        path = Path(path)
        data = self.to_bytes(_format_from_suffix(path))
        try:
            path.write_bytes(data)
        except OSError as error:
            reason = error.strerror or str(error)
            raise DefectMapError(f"cannot write defect map '{path}': {reason}") from None


# --------------------------------------------------------------------------------------------
# Simulation helpers
# --------------------------------------------------------------------------------------------

_RADIUS = CLUSTER_WINDOW - 1


def _block(blocked, x, y):
    blocked[max(0, y - _RADIUS):y + _RADIUS + 1, max(0, x - _RADIUS):x + _RADIUS + 1] = True


def _place_isolated(rng, width, height, count, blocked):
    """Flat indices of `count` pixels, each > 4 pixels (Chebyshev) from the others."""
    pixels = width * height
    accepted = []
    tried = 0
    limit = 200 * count + 10_000
    while len(accepted) < count:
        if tried > limit:
            raise DefectMapError(
                f"could not place {count} isolated defects on a {width} x {height} panel "
                f"(placed {len(accepted)}): the panel is too small for this class"
            )
        batch = rng.integers(0, pixels, size=max(256, 2 * (count - len(accepted))))
        tried += batch.size
        for p in batch.tolist():
            y, x = divmod(p, width)
            if blocked[y, x]:
                continue
            accepted.append(p)
            _block(blocked, x, y)
            if len(accepted) == count:
                break
    return np.asarray(accepted, dtype=np.int64)


_PAIR_OFFSETS = np.array(
    [(dx, dy) for dy in range(-_RADIUS, _RADIUS + 1) for dx in range(-_RADIUS, _RADIUS + 1)
     if (dx, dy) != (0, 0)]
)


def _place_pairs(rng, width, height, count, blocked, *, isolate):
    """Flat indices of `count` pairs of free pixels, each pair within one 5 x 5 window.

    `blocked` marks taken pixels (with `isolate`, also every pixel within 4 of a defect).
    """
    pixels = width * height
    result = []
    tried = 0
    limit = 200 * count + 10_000
    while len(result) < 2 * count:
        if tried > limit:
            raise DefectMapError(
                f"could not place {count} extra clusters on a {width} x {height} panel"
            )
        tried += 1
        p = int(rng.integers(0, pixels))
        ay, ax = divmod(p, width)
        if blocked[ay, ax]:
            continue
        for dx, dy in _PAIR_OFFSETS[rng.permutation(len(_PAIR_OFFSETS))].tolist():
            bx, by = ax + dx, ay + dy
            if 0 <= bx < width and 0 <= by < height and not blocked[by, bx]:
                break
        else:
            continue
        result.extend((p, by * width + bx))
        for x, y in ((ax, ay), (bx, by)):
            if isolate:
                _block(blocked, x, y)
            else:
                blocked[y, x] = True
    return np.asarray(result, dtype=np.int64)


# --------------------------------------------------------------------------------------------
# File format helpers
# --------------------------------------------------------------------------------------------


def _check_format(fmt):
    name = str(fmt).strip().lower().lstrip(".")
    if name not in _FORMATS:
        raise DefectMapError(
            f"unknown defect map format {fmt!r}: use one of {', '.join(_FORMATS)}"
        )
    return name


def _format_from_suffix(path):
    suffix = path.suffix.lower()
    if suffix.lstrip(".") not in _FORMATS:
        raise DefectMapError(
            f"unsupported defect map suffix {suffix or '(none)'!r} of '{path}': use one of "
            + ", ".join("." + f for f in _FORMATS)
        )
    return suffix.lstrip(".")


def _check_expected_size(width, height, expected_width, expected_height):
    if expected_width is not None and expected_width != width:
        raise DefectMapError(
            f"the map is for a {width} x {height} panel but width={expected_width!r} was given"
        )
    if expected_height is not None and expected_height != height:
        raise DefectMapError(
            f"the map is for a {width} x {height} panel but height={expected_height!r} "
            "was given"
        )


def _parse(data, fmt, *, width, height, source):
    try:
        if fmt == "png":
            if isinstance(data, str):
                raise DefectMapError("PNG data must be bytes, got str")
            return _parse_png(data, width=width, height=height)
        text = data if isinstance(data, str) else _decode(data)
        if fmt == "json":
            return _parse_json(text, width=width, height=height)
        return _parse_csv(text, width=width, height=height)
    except DefectMapError as error:
        message = str(error)
        if message.startswith("is not"):
            raise DefectMapError(f"'{source}' {message}") from None
        raise DefectMapError(f"{source}: {message}") from None


def _decode(data):
    try:
        return bytes(data).decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise DefectMapError(f"not UTF-8 text (byte {error.start})") from None


def _json_text(defect_map):
    data = defect_map.to_json_dict()
    head = ",\n".join(
        f"  {json.dumps(key)}: {json.dumps(data[key])}"
        for key in ("format", "version", "width", "height")
    )
    body = ",\n".join("    " + json.dumps(entry) for entry in data["defects"])
    defects = "[\n" + body + "\n  ]" if body else "[]"
    return "{\n" + head + ',\n  "defects": ' + defects + "\n}\n"


def _parse_json(text, *, width, height):
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise DefectMapError(
            f"malformed JSON: {error.msg} at line {error.lineno} column {error.colno}"
        ) from None
    return DefectMap.from_json_dict(data, width=width, height=height)


def _csv_text(defect_map):
    out = io.StringIO()
    out.write(f"# width={defect_map.width}\n# height={defect_map.height}\n")
    out.write(",".join(_CSV_HEADER) + "\n")
    for d in defect_map.defects:
        if d.type == TYPE_STUCK:
            out.write(f"{d.x},{d.y},{d.type},{_channel_name(d.channel)},{d.state}\n")
        else:
            out.write(f"{d.x},{d.y},{d.type},,\n")
    return out.getvalue()


_SIZE_COMMENT = re.compile(r"#\s*(width|height)\s*[=:]\s*(.*?)\s*$", re.IGNORECASE)


def _csv_int(text, name, lineno):
    text = text.strip()
    if not re.fullmatch(r"[+-]?\d+", text):
        raise DefectMapError(f"line {lineno}: {name}={text!r} is not an integer")
    return int(text)


def _parse_csv(text, *, width, height):
    size = {"width": None, "height": None}
    header_seen = False
    defects, lines = [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            match = _SIZE_COMMENT.fullmatch(stripped)
            if match:
                key = match.group(1).lower()
                value = _csv_int(match.group(2), key, lineno)
                if value <= 0:
                    raise DefectMapError(f"line {lineno}: {key}={value} is not positive")
                if size[key] is not None and size[key] != value:
                    raise DefectMapError(
                        f"line {lineno}: {key}={value} contradicts {key}={size[key]} above"
                    )
                size[key] = value
            continue
        fields = [f.strip() for f in next(csv.reader([stripped]))]
        if not header_seen:
            if tuple(f.lower() for f in fields) != _CSV_HEADER:
                raise DefectMapError(
                    f"line {lineno}: expected the header {','.join(_CSV_HEADER)!r}, "
                    f"got {stripped!r}"
                )
            header_seen = True
            continue
        if len(fields) != len(_CSV_HEADER):
            raise DefectMapError(
                f"line {lineno}: expected {len(_CSV_HEADER)} fields "
                f"({','.join(_CSV_HEADER)}), got {len(fields)}: {stripped!r}"
            )
        x, y, kind = (_csv_int(v, n, lineno) for v, n in zip(fields[:3], _CSV_HEADER))
        channel_text, state_text = fields[3], fields[4]
        channel = None
        if channel_text:
            channel = _parse_channel(channel_text)
            if channel is None:
                raise DefectMapError(
                    f"line {lineno}: channel={channel_text!r} is not r, g, b or 0..2"
                )
        state = _csv_int(state_text, "state", lineno) if state_text else None
        defects.append(Defect(x, y, kind, channel, state))
        lines.append(lineno)
    if not header_seen:
        raise DefectMapError(f"no CSV header line {','.join(_CSV_HEADER)!r}")
    if width is not None:
        size["width"] = width
    if height is not None:
        size["height"] = height
    missing = [key for key in ("width", "height") if size[key] is None]
    if missing:
        raise DefectMapError(
            f"the CSV file does not give the panel {' and '.join(missing)}: pass width= and "
            "height=, or add '# width=W' and '# height=H' lines before the header"
        )
    try:
        return DefectMap(size["width"], size["height"], defects)
    except DefectMapError as error:
        index = getattr(error, "defect_index", None)
        if index is None:
            raise
        raise DefectMapError(f"line {lines[index]}: {error}") from None


def _png_bytes(defect_map):
    import imageio.v3 as iio

    mask, values = defect_map._arrays()
    image = np.full(mask.shape, _PNG_GOOD, dtype=np.uint8)
    image[mask & (values == 1)] = _PNG_ON
    image[mask & (values == 0)] = _PNG_OFF
    return iio.imwrite("<bytes>", image, plugin="pillow", extension=".png")


def _parse_png(data, *, width, height):
    import imageio.v3 as iio

    try:
        image = iio.imread(bytes(data), plugin="pillow", extension=".png")
    except Exception as error:  # imageio raises OSError, ValueError or a plugin's error
        raise DefectMapError(f"cannot decode PNG data (is it a PNG file?): {error}") from None
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in (3, 4):
        channels = 1 if image.ndim == 2 else (image.shape[2] if image.ndim == 3 else None)
        kind = {1: "grayscale", 2: "grayscale + alpha"}.get(channels, f"{channels}-channel")
        raise DefectMapError(
            "is not a defect mask: expected an 8-bit RGB image, got a "
            f"{kind} image of dtype {image.dtype} and shape {image.shape}"
        )
    image = image[:, :, :3]
    rows, cols = image.shape[:2]
    if (width is not None and width != cols) or (height is not None and height != rows):
        raise DefectMapError(
            f"the mask is {cols} x {rows} pixels but the panel is "
            f"{width if width is not None else cols} x {height if height is not None else rows}"
        )
    bad = (image != _PNG_GOOD) & (image != _PNG_OFF) & (image != _PNG_ON)
    if bad.any():
        y, x, c = (int(i) for i in np.argwhere(bad)[0])
        raise DefectMapError(
            f"is not a defect mask: found value {int(image[y, x, c])} at x={x}, y={y}, "
            f"channel {_channel_name(c)} (expected {_PNG_GOOD} good, {_PNG_OFF} stuck off, "
            f"{_PNG_ON} stuck on)"
        )
    mask = image != _PNG_GOOD
    return DefectMap.from_arrays(mask, (image == _PNG_ON).astype(np.float32))
