"""The defect map model: :class:`Defect` and :class:`DefectMap` (validation, arrays, entry points).

Classification, simulation and the file formats live in :mod:`.iso`, :mod:`.simulate` and
:mod:`.io`; the :class:`DefectMap` methods are their public entry points.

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

from dataclasses import dataclass, field
from itertools import repeat
from operator import attrgetter

import numpy as np

from ..errors import DefectMapError
from .io import channel_name, decode, encode, entry_error, from_json_dict, json_dict, parse_channel, read, write
from .iso import (
    NO_CHANNEL,
    TYPE_DEAD,
    TYPE_HOT,
    TYPE_NAMES,
    TYPE_STUCK,
    classify_counts,
    count_clusters,
    is_int,
)
from .simulate import simulate_columns

__all__ = ["Defect", "DefectMap", "MAX_PANEL_SIDE"]

MAX_PANEL_SIDE = 1 << 20
"""Largest panel width or height in pixels (1,048,576): far beyond any display, and small enough
that every sub-pixel index ``(y * W + x) * 3 + c`` fits in int64."""

_IMPLIED_STATE = {TYPE_HOT: 1, TYPE_DEAD: 0}
_FIELDS = ("x", "y", "type", "channel", "state")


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


def _check_size(width, height):
    """Validated ``(width, height)`` as ints: positive and at most :data:`MAX_PANEL_SIDE`."""
    for name, value in (("width", width), ("height", height)):
        if not is_int(value) or value <= 0:
            raise DefectMapError(f"{name} must be a positive integer, got {value!r}")
        if value > MAX_PANEL_SIDE:
            raise DefectMapError(
                f"{name}={value} is larger than the largest supported panel side "
                f"({MAX_PANEL_SIDE} pixels)"
            )
    return int(width), int(height)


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
        raise entry_error(index, f"expected a Defect, got {type(defect).__name__}")
    values = {}
    for name in ("x", "y", "type"):
        value = getattr(defect, name)
        if not is_int(value):
            raise entry_error(
                index, f"{name} must be an integer, got {value!r} ({type(value).__name__})"
            )
        values[name] = int(value)
    x, y, kind = values["x"], values["y"], values["type"]
    if not 0 <= x < width:
        raise entry_error(
            index, f"x={x} out of range 0..{width - 1} for a {width} x {height} panel"
        )
    if not 0 <= y < height:
        raise entry_error(
            index, f"y={y} out of range 0..{height - 1} for a {width} x {height} panel"
        )
    if kind not in TYPE_NAMES:
        raise entry_error(
            index,
            f"type={kind!r} is not an ISO 13406-2 defect type "
            "(1 hot, 2 dead, 3 stuck sub-pixel)",
        )
    if kind == TYPE_STUCK:
        channel = parse_channel(defect.channel)
        if channel is None:
            raise entry_error(
                index,
                f"channel={defect.channel!r} is not a channel: a type 3 defect needs "
                "0, 1, 2 or 'r', 'g', 'b'",
            )
        state = defect.state
        if not is_int(state) or state not in (0, 1):
            raise entry_error(
                index,
                f"state={state!r} is not a state: a type 3 defect needs 0 (stuck off) "
                "or 1 (stuck on)",
            )
        return x, y, kind, channel, int(state)
    if defect.channel is not None:
        raise entry_error(
            index,
            f"channel={defect.channel!r} given for a type {kind} ({TYPE_NAMES[kind]}) "
            "defect, which covers all three channels: use None",
        )
    implied = _IMPLIED_STATE[kind]
    if defect.state is not None and not (is_int(defect.state) and defect.state == implied):
        raise entry_error(
            index,
            f"state={defect.state!r} contradicts type {kind} ({TYPE_NAMES[kind]} pixels "
            f"are stuck at {implied}): use None",
        )
    return x, y, kind, None, None


_NONE_TYPE = type(None)
_INVALID = -2
"""Code of a channel or state value the vectorised check rejects (the per-entry check names it)."""
_COLUMN_TYPES = frozenset({int, str, _NONE_TYPE})
"""Types the vectorised check reads in channel and state columns; any other (bool, float, a NumPy
integer) sends the whole list through the per-entry check, which knows every accepted form."""


def _plain_int_column(values, n):
    """int64 array of `values` when every one is a plain int that fits; else None."""
    if n and set(map(type, values)) != {int}:
        return None
    try:
        return np.fromiter(values, dtype=np.int64, count=n)
    except OverflowError:
        return None


def _channel_code(value):
    if value is None:
        return NO_CHANNEL
    channel = parse_channel(value)
    return _INVALID if channel is None else channel


def _state_code(value):
    if value is None:
        return NO_CHANNEL
    return value if type(value) is int and value in (0, 1) else _INVALID


def _coded_column(values, n, code):
    """Codes of a channel or state column (one `code` call per distinct value), whether any value
    was a str, or None when a value has a type outside :data:`_COLUMN_TYPES`."""
    if not set(map(type, values)) <= _COLUMN_TYPES:
        return None
    # One code per distinct value; bools are excluded above, so 1 and True never share a key.
    table = {value: code(value) for value in set(values)}
    codes = np.fromiter(map(table.__getitem__, values), dtype=np.int64, count=n)
    has_str = any(type(value) is str for value in table)
    return codes, has_str


def _normalise_columns(width, height, xs, ys, kinds, channels, states):
    """Validate and normalise a whole entry list at once; None when it needs the per-entry check.

    Parameters
    ----------
    width, height : int
        The validated panel size.
    xs, ys, kinds, channels, states : list
        The raw field values of every entry, as :class:`Defect` would hold them.

    Returns
    -------
    columns : tuple of ndarray or None
        ``(x, y, type, channel, state, plain)``: int64 columns with :data:`NO_CHANNEL` for the
        channel and state of type 1 and 2 entries, and ``plain`` (bool) True where the entry is
        already in normal form (integer channel, no state on a type 1 or 2 entry). None when any
        entry is invalid or has a form only :func:`_normalise_defect` reads: that check then
        runs over the list, names the first bad entry, or normalises the rest (NumPy integers,
        say); so this function never decides an error message.
    """
    n = len(xs)
    x, y, kind = (_plain_int_column(column, n) for column in (xs, ys, kinds))
    channel_codes = _coded_column(channels, n, _channel_code)
    state_codes = _coded_column(states, n, _state_code)
    if x is None or y is None or kind is None or channel_codes is None or state_codes is None:
        return None
    (channel, channel_has_str), (state, _) = channel_codes, state_codes
    stuck = kind == TYPE_STUCK
    whole = (kind == TYPE_HOT) | (kind == TYPE_DEAD)
    implied = np.where(kind == TYPE_HOT, 1, 0)
    valid = (
        (x >= 0) & (x < width) & (y >= 0) & (y < height) & (stuck | whole)
        & np.where(stuck, (channel >= 0) & (state >= 0),
                   (channel == NO_CHANNEL) & ((state == NO_CHANNEL) | (state == implied)))
    )
    if not valid.all():
        return None
    plain = np.where(stuck, True, state == NO_CHANNEL)
    if channel_has_str:
        plain &= ~stuck | np.fromiter(map(isinstance, channels, repeat(int)), dtype=bool, count=n)
    return x, y, kind, channel, np.where(stuck, state, NO_CHANNEL), plain


def _normalise_entries(entries, width, height):
    """Validate entries one at a time (the check that names the first bad entry); the columns
    :func:`_normalise_columns` returns."""
    plain = np.fromiter((_is_canonical(d, width, height) for d in entries), dtype=bool,
                        count=len(entries))
    rows = [
        (d.x, d.y, d.type, d.channel, d.state) if ok else _normalise_defect(i, d, width, height)
        for i, (d, ok) in enumerate(zip(entries, plain.tolist()))
    ]
    n = len(rows)
    x = np.fromiter((r[0] for r in rows), dtype=np.int64, count=n)
    y = np.fromiter((r[1] for r in rows), dtype=np.int64, count=n)
    kind = np.fromiter((r[2] for r in rows), dtype=np.int64, count=n)
    channel = np.fromiter(
        (NO_CHANNEL if r[3] is None else r[3] for r in rows), dtype=np.int64, count=n
    )
    state = np.fromiter(
        (NO_CHANNEL if r[4] is None else r[4] for r in rows), dtype=np.int64, count=n
    )
    return x, y, kind, channel, state, plain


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
    raise entry_error(
        later,
        f"sub-pixel x={px}, y={py}, channel {channel_name(sub_pixel)} is already taken by "
        f"defect #{earlier} (type {int(kind[earlier])}); a type 1 or 2 defect covers all "
        "three sub-pixels of its pixel",
    )


@dataclass(frozen=True, repr=False)
class DefectMap:
    """The ISO 13406-2 defects of one ``width`` x ``height`` panel.

    Parameters
    ----------
    width, height : int
        Panel size in pixels (W columns, H rows), each from 1 to :data:`MAX_PANEL_SIDE`
        (2^20 = 1,048,576).
    defects : sequence of Defect
        The defects; stored as a tuple in raster order (by ``y``, ``x``, then ``channel``), so
        two maps with the same defects compare equal whatever order they were given in.

    Raises
    ------
    DefectMapError
        If the size is not positive or exceeds :data:`MAX_PANEL_SIDE`, or an entry is out of
        range, of an unknown type, has a bad channel or state, or takes a sub-pixel an earlier
        entry already holds (a type 1 or 2 defect holds all three). The message names the
        entry's index in the input, e.g.
        ``"defect #17: x=1280 out of range 0..1279 for a 1280 x 720 panel"``.

    See Also
    --------
    DefectMap.simulate, DefectMap.from_columns, DefectMap.from_arrays, DefectMap.read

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
        columns = None
        if not entries or set(map(type, entries)) == {Defect}:
            fields = [list(map(attrgetter(name), entries)) for name in _FIELDS]
            columns = _normalise_columns(width, height, *fields)
        if columns is None:
            columns = _normalise_entries(entries, width, height)
        self._set_state(width, height, *columns, entries)

    @classmethod
    def _assemble(cls, width, height, x, y, kind, channel, state, plain, entries=None):
        """A map of validated, normalised int64 columns (see :func:`_normalise_columns`), no
        :meth:`__post_init__`; ``entries``, when given, are the input's Defects (reused where
        ``plain``)."""
        defect_map = cls.__new__(cls)
        defect_map._set_state(width, height, x, y, kind, channel, state, plain, entries)
        return defect_map

    def _set_state(self, width, height, x, y, kind, channel, state, plain, entries):
        """Check duplicates, sort to raster order, build the Defect tuple and the columns."""
        _check_duplicates(x, y, kind, channel, width)
        order = np.lexsort((channel, x, y))
        columns = {
            "x": x[order], "y": y[order], "type": kind[order],
            "channel": channel[order], "state": state[order],
        }
        for array in columns.values():
            array.setflags(write=False)
        if entries is not None and plain.all():
            normalised = tuple(map(entries.__getitem__, order.tolist()))
        else:
            optional = [
                np.where(columns[name] == NO_CHANNEL, None, columns[name].astype(object)).tolist()
                for name in ("channel", "state")
            ]
            fresh = map(Defect, *(columns[name].tolist() for name in ("x", "y", "type")), *optional)
            if entries is None:
                normalised = tuple(fresh)
            else:  # keep the caller's Defect objects where they are already in normal form
                normalised = tuple(
                    entries[i] if keep else made
                    for i, keep, made in zip(order.tolist(), plain[order].tolist(), fresh)
                )
        object.__setattr__(self, "width", width)
        object.__setattr__(self, "height", height)
        object.__setattr__(self, "defects", normalised)
        object.__setattr__(self, "_columns", columns)

    def __getstate__(self):
        # The fixed arrays are a cache (11 MB for a 1280 x 720 panel): rebuilt, not pickled.
        state = dict(self.__dict__)
        state.pop("_array_cache", None)
        state.pop("_subpixel_cache", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        for array in self._columns.values():  # unpickled arrays come back writeable
            array.setflags(write=False)

    def __repr__(self):
        counts = self.counts()
        return (
            f"DefectMap(width={self.width}, height={self.height}, defects=<{len(self.defects)}: "
            f"{counts['type1']} type 1, {counts['type2']} type 2, {counts['type3']} type 3>)"
        )

    # ---- arrays -----------------------------------------------------------------------------

    def _flat_fixed(self):
        """Flat sub-pixel indices ``(y * W + x) * 3 + channel`` of the stuck sub-pixels (whole
        pixels first, then type 3, each in raster order) and their values as bools (stuck at 1)."""
        c = self._columns
        whole = c["type"] != TYPE_STUCK
        whole_first = (c["y"][whole] * self.width + c["x"][whole]) * 3
        stuck = ~whole
        stuck_index = (c["y"][stuck] * self.width + c["x"][stuck]) * 3 + c["channel"][stuck]
        index = np.concatenate([(whole_first[:, None] + np.arange(3)).ravel(), stuck_index])
        stuck_at = np.concatenate([np.repeat(c["type"][whole] == TYPE_HOT, 3), c["state"][stuck] == 1])
        return index, stuck_at

    def _arrays(self):
        """The (mask, values) pair, built on first use and kept: the map is immutable."""
        cached = self.__dict__.get("_array_cache")
        if cached is None:
            n_pixels = self.height * self.width
            index, stuck_at = self._flat_fixed()  # one scatter per array
            mask = np.zeros(n_pixels * 3, dtype=bool)
            values = np.zeros(n_pixels * 3, dtype=np.float32)
            mask[index] = True
            values[index] = stuck_at
            shape = (self.height, self.width, 3)
            mask, values = mask.reshape(shape), values.reshape(shape)
            mask.setflags(write=False)
            values.setflags(write=False)
            cached = (mask, values)
            object.__setattr__(self, "_array_cache", cached)
        return cached

    def fixed_subpixels(self):
        """The stuck sub-pixels as coordinates: ``(rows, columns, channels, values)``.

        The same as ``np.nonzero(self.fixed_mask)`` and :attr:`fixed_values` at those places,
        in that order (raster order: row, column, channel), from the defects themselves rather
        than a scan of the panel-sized mask (10 ms for a prototype panel). Read-only arrays
        (int64 coordinates, float32 values), built on first use and kept.
        """
        cached = self.__dict__.get("_subpixel_cache")
        if cached is None:
            index, stuck_at = self._flat_fixed()
            order = np.argsort(index, kind="stable")  # the indices are distinct
            flat = index[order]
            pixel, channel = np.divmod(flat, 3)
            row, column = np.divmod(pixel, self.width)
            cached = (row, column, channel, stuck_at[order].astype(np.float32))
            for array in cached:
                array.setflags(write=False)
            object.__setattr__(self, "_subpixel_cache", cached)
        return cached

    @property
    def fixed_mask(self):
        """ndarray of bool, shape (H, W, 3): True where a sub-pixel is stuck.

        Eq. S.4's ``D`` selects these sub-pixels. Built on first access and then the same
        read-only array every time (the map is immutable, and a panel's correction reads it
        several times); ``.copy()`` it to get an array to change.
        """
        return self._arrays()[0]

    @property
    def fixed_values(self):
        """ndarray of float32, shape (H, W, 3): the stuck sub-pixels' values, 0 elsewhere.

        Type 1 gives 1 on all three channels, type 2 gives 0, type 3 its `state` on its
        channel: eq. S.4's ``d``. Like :attr:`fixed_mask`, one read-only array built on first
        access.
        """
        return self._arrays()[1]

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
            "clusters_type12": count_clusters(c["x"][whole], c["y"][whole]),
            "clusters_type3": count_clusters(c["x"][~whole], c["y"][~whole]),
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
        counts = {**self.counts(), **self.cluster_counts()}
        return classify_counts(counts, self.width * self.height)

    # ---- construction -----------------------------------------------------------------------

    @classmethod
    def _from_columns(cls, width, height, x, y, kind, channel, state):
        """Build a map from integer arrays (channel/state ignored where kind != 3)."""
        stuck = np.asarray(kind) == TYPE_STUCK
        channel = np.where(stuck, channel, NO_CHANNEL).tolist()
        state = np.where(stuck, state, NO_CHANNEL).tolist()
        x, y, kind = (np.asarray(column).tolist() for column in (x, y, kind))
        return cls.from_columns(
            width, height, x, y, kind,
            [None if c == NO_CHANNEL else c for c in channel],
            [None if s == NO_CHANNEL else s for s in state],
        )

    @classmethod
    def from_columns(cls, width, height, x, y, type, channel, state):
        """Build a map from one sequence per :class:`Defect` field (entry ``i`` is
        ``Defect(x[i], y[i], type[i], channel[i], state[i])``).

        Parameters
        ----------
        width, height : int
            Panel size in pixels.
        x, y, type, channel, state : sequence
            Equal lengths; the values each field of :class:`Defect` accepts (``channel`` and
            ``state`` None for types 1 and 2, ``channel`` 0..2 or ``'r'``, ``'g'``, ``'b'``).

        Returns
        -------
        defect_map : DefectMap
            Equal to ``DefectMap(width, height, [Defect(*e) for e in zip(x, y, type, channel,
            state)])``.

        Raises
        ------
        DefectMapError
            As the constructor, naming the entry's index.

        Notes
        -----
        The file readers build maps here. The whole list is checked with NumPy at once; only
        when that check fails (or meets a form it does not read, such as NumPy integers) do the
        entries go one at a time through the constructor's check, which names the first bad
        one. Both give the same map.
        """
        width, height = _check_size(width, height)
        fields = [list(column) for column in (x, y, type, channel, state)]
        if len({len(column) for column in fields}) > 1:
            raise DefectMapError(
                "x, y, type, channel and state must have one value per defect, got lengths "
                + ", ".join(str(len(column)) for column in fields)
            )
        columns = _normalise_columns(width, height, *fields)
        if columns is None:
            return cls(width, height, list(map(Defect, *fields)))
        return cls._assemble(width, height, *columns)

    @classmethod
    def from_records(cls, width, height, records):
        """Build a map from ``(x, y, type, channel, state)`` tuples (validated as entries of
        :class:`Defect`; ``channel`` and ``state`` None for types 1 and 2).

        Raises
        ------
        DefectMapError
            As the constructor, naming the record's index.
        """
        records = [tuple(record) for record in records]
        if any(len(record) != len(_FIELDS) for record in records):  # the TypeError Defect gives
            return cls(width, height, [Defect(*record) for record in records])
        columns = list(zip(*records)) if records else [()] * len(_FIELDS)
        return cls.from_columns(width, height, *columns)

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
            other, so the map has no clusters but the asked-for `clusters` and classifies as
            exactly this class whenever some type's ``floor(allowed)`` is > 0 (as class I
            otherwise).
        density_multiplier : float, optional
            Simulate ``round(limit_IV * density_multiplier * W * H / 1e6)`` defects of each
            type, where ``limit_IV`` is the class IV density: 10 gives 500 / 1,500 / 5,000 per
            million pixels (the seed's Figure S.13), 100 gives Figure S.14's densities. Up to
            1 no count exceeds class IV's ``floor(allowed)``, so 1 gives class IV's counts.
            Positions are drawn uniformly without replacement, one defect per pixel, so
            clusters form as chance has it (at 1 on the prototype panel, 2 seeds of 0-199 give
            more type 1/2 clusters than class IV allows).
        seed : int or numpy.random.Generator, optional
            Seed of ``numpy.random.default_rng``; the same arguments give the same map.
        clusters : int, optional
            This many clusters, each a pair of defects of one type within one 5 x 5 window.
            With `iso_class` the pairs are part of the class's defects and count against its
            cluster limits (type 1/2 pairs against "clusters of type 1 or 2", type 3 pairs
            against "clusters of type 3"; class I allows none), the type drawn with the class
            IV proportions (50 : 150 : 500) among the types with room left; each pair lies
            more than 4 pixels from every other defect, so the map has exactly `clusters`
            clusters and still classifies as `iso_class`. With `density_multiplier` the pairs
            are added to the density's defects, the type drawn with the class IV proportions,
            and a pair may touch other defects.

        Returns
        -------
        defect_map : DefectMap

        Raises
        ------
        DefectMapError
            If not exactly one of `iso_class` and `density_multiplier` is given, either is
            invalid, `clusters` is negative or more than `iso_class` allows, or the defects do
            not fit on the panel.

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
        columns = simulate_columns(width, height, iso_class=iso_class,
                                   density_multiplier=density_multiplier, seed=seed, clusters=clusters)
        return cls._from_columns(width, height, *columns)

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
        height, width = mask.shape[:2]
        # Everything past here looks only at the pixels with a fixed sub-pixel (a few thousand of
        # a million): whole-panel reductions over the last axis of 3 are slow in NumPy.
        flat_mask, flat_values = mask.reshape(-1, 3), values.reshape(-1, 3)
        pixels = np.flatnonzero(flat_mask[:, 0] | flat_mask[:, 1] | flat_mask[:, 2])
        fixed, stuck_at = flat_mask[pixels], flat_values[pixels]
        bad = fixed & (stuck_at != 0) & (stuck_at != 1)
        if bad.any():
            row, c = (int(i) for i in np.argwhere(bad)[0])  # the first in raster order
            y, x = divmod(int(pixels[row]), width)
            raise DefectMapError(
                f"fixed value {float(stuck_at[row, c])!r} at x={x}, y={y}, channel "
                f"{channel_name(c)} is neither 0 (stuck off) nor 1 (stuck on)"
            )
        width, height = _check_size(width, height)
        stuck_on = fixed & (stuck_at == 1)
        full = fixed.all(axis=1)
        hot = full & stuck_on.all(axis=1)
        dead = full & ~stuck_on.any(axis=1)
        single_row, single_channel = np.nonzero(fixed & ~(hot | dead)[:, None])
        whole_pixels = pixels[hot | dead]
        entry_pixels = np.concatenate([whole_pixels, pixels[single_row]])
        none = np.full(whole_pixels.size, NO_CHANNEL)
        return cls._assemble(
            width, height,
            entry_pixels % width,
            entry_pixels // width,
            np.concatenate([np.where(hot[hot | dead], TYPE_HOT, TYPE_DEAD),
                            np.full(single_row.size, TYPE_STUCK)]),
            np.concatenate([none, single_channel]),
            np.concatenate([none, stuck_on[single_row, single_channel].astype(np.int64)]),
            np.ones(entry_pixels.size, dtype=bool),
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
        return json_dict(self)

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
        return from_json_dict(cls, data, width=width, height=height)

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
        return decode(cls, data, fmt, width=width, height=height, source="<bytes>")

    def to_bytes(self, fmt):
        """Return the map encoded as `fmt` (``'json'``, ``'csv'`` or ``'png'``)."""
        return encode(self, fmt)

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
        return read(cls, path, width=width, height=height)

    def write(self, path):
        """Write the map to `path`, choosing the format by suffix (see :meth:`read`).

        Raises
        ------
        DefectMapError
            If the suffix is not ``.json``, ``.csv`` or ``.png``, or the file cannot be
            written.
        """
        write(self, path)
