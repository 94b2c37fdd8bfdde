"""Seeded simulation of ISO 13406-2 defect maps (the seed's Figures S.13 and S.14).

:func:`simulate_columns` draws the defects; :meth:`defectfix.defects.DefectMap.simulate` is the
public entry and documents the options.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import DefectMapError
from .iso import (
    CLUSTER_WINDOW,
    ISO_LIMITS_PER_MILLION,
    NO_CHANNEL,
    TYPE_DEAD,
    TYPE_HOT,
    TYPE_STUCK,
    allowed_counts,
    is_int,
)

__all__ = ["simulate_columns"]


def simulate_columns(width, height, *, iso_class=None, density_multiplier=None, seed=0, clusters=0):
    """Draw a random defect map as integer columns (see :meth:`DefectMap.simulate`).

    Parameters
    ----------
    width, height : int
        Panel size in pixels, already validated.
    iso_class, density_multiplier, seed, clusters
        As :meth:`defectfix.defects.DefectMap.simulate`.

    Returns
    -------
    x, y, kind, channel, state : ndarray of int64
        One entry per defect; ``channel`` and ``state`` are :data:`NO_CHANNEL` where ``kind`` is
        not type 3.

    Raises
    ------
    DefectMapError
        For bad options or defects that do not fit on the panel.
    """
    if (iso_class is None) == (density_multiplier is None):
        raise DefectMapError(
            "give exactly one of iso_class and density_multiplier, got "
            f"iso_class={iso_class!r}, density_multiplier={density_multiplier!r}"
        )
    if not is_int(clusters) or clusters < 0:
        raise DefectMapError(f"clusters must be a non-negative integer, got {clusters!r}")
    pixels = width * height
    rng = np.random.default_rng(seed)
    if iso_class is not None:
        allowed = allowed_counts(iso_class, pixels)
        most = [math.floor(allowed[key]) for key in _TYPE_KEYS]
        pair_kind = _pair_kinds_within_class(rng, iso_class, allowed, most, clusters, width, height)
        # the pairs' defects are part of the class's most, not added to it
        wanted = [n - 2 * int(np.count_nonzero(pair_kind == kind)) for n, kind in zip(most, _TYPES)]
    else:
        wanted = _density_counts(density_multiplier, pixels)
        pair_kind = None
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
    kind = np.repeat(_TYPES, wanted)
    channel = np.full(total, NO_CHANNEL, dtype=np.int64)
    state = np.full(total, NO_CHANNEL, dtype=np.int64)
    n3 = wanted[2]
    channel[total - n3:] = rng.integers(0, 3, size=n3)
    state[total - n3:] = rng.integers(0, 2, size=n3)
    if clusters:
        pair_flat = _place_pairs(rng, width, height, clusters, blocked, isolate=isolate)
        if pair_kind is None:
            pair_kind = rng.choice(_TYPES, size=clusters, p=_CLASS_IV_WEIGHTS)
        pair_kind = np.repeat(pair_kind, 2)
        pair_channel = rng.integers(0, 3, size=2 * clusters)
        pair_state = rng.integers(0, 2, size=2 * clusters)
        flat = np.concatenate([flat, pair_flat])
        kind = np.concatenate([kind, pair_kind])
        channel = np.concatenate([channel, pair_channel])
        state = np.concatenate([state, pair_state])
    y, x = np.divmod(np.asarray(flat, dtype=np.int64), width)
    return x, y, kind, channel, state


_TYPE_KEYS = ("type1", "type2", "type3")
_TYPES = np.array([TYPE_HOT, TYPE_DEAD, TYPE_STUCK])
_CLASS_IV_WEIGHTS = np.array([ISO_LIMITS_PER_MILLION["IV"][key] for key in _TYPE_KEYS], float)
_CLASS_IV_WEIGHTS /= _CLASS_IV_WEIGHTS.sum()  # 50 : 150 : 500


def _density_counts(density_multiplier, pixels):
    """Defects of each type at a multiple of the class IV densities (see :meth:`DefectMap.simulate`)."""
    try:
        multiplier = float(density_multiplier)
    except (TypeError, ValueError):
        multiplier = math.nan
    if isinstance(density_multiplier, bool) or not (math.isfinite(multiplier) and multiplier >= 0):
        raise DefectMapError(f"density_multiplier must be a finite number >= 0, got {density_multiplier!r}")
    limits = ISO_LIMITS_PER_MILLION["IV"]
    counts = [round(limits[key] * multiplier * pixels / 1e6) for key in _TYPE_KEYS]
    if multiplier <= 1:  # rounding up must not leave class IV: 1x class IV is class IV
        counts = [min(n, math.floor(limits[key] * pixels / 1e6)) for n, key in zip(counts, _TYPE_KEYS)]
    return counts


def _pair_kinds_within_class(rng, iso_class, allowed, most, clusters, width, height):
    """The types of `clusters` pairs that keep the map within `iso_class`.

    Each pair is one cluster of two defects of one type. The type 1 / 2 pairs stay within the
    class's type 1/2 cluster limit, the type 3 pairs within its type 3 cluster limit, and every
    type keeps at most `most` defects (singles and pairs together). Types are drawn with the
    class IV proportions among those with room left. Draws nothing for no clusters.
    """
    most12 = min(math.floor(allowed["clusters_type12"]), most[0] // 2 + most[1] // 2)
    most3 = min(math.floor(allowed["clusters_type3"]), most[2] // 2)
    if clusters > most12 + most3:
        raise DefectMapError(
            f"class {iso_class} allows at most {most12 + most3} cluster(s) on a {width} x {height} panel "
            f"({most12} of type 1/2, {most3} of type 3), got clusters={clusters}")
    pairs = np.zeros(3, dtype=np.int64)  # hot, dead, stuck pairs so far
    kinds = []
    for _ in range(clusters):
        room12 = most12 - pairs[0] - pairs[1]
        room = np.array([min(room12, most[0] // 2 - pairs[0]), min(room12, most[1] // 2 - pairs[1]),
                         most3 - pairs[2]]) > 0
        weights = _CLASS_IV_WEIGHTS * room
        pick = int(rng.choice(3, p=weights / weights.sum()))
        pairs[pick] += 1
        kinds.append(_TYPES[pick])
    return np.array(kinds, dtype=np.int64)


# Placement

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
