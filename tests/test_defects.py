"""Tests of defectfix.defects: ISO 13406-2 defect maps.

Oracles: the limits table is DESIGN.md's (Table S.1 of the seed plus the standard's cluster
columns); class boundaries are hand-computed from it; clusters are checked against a
brute-force O(n^2) union-find written here; the fixed arrays against a plain per-defect loop.
"""

import json
import math

import imageio.v3 as iio
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from defectfix.defects import (
    ISO_CLASSES,
    ISO_LIMITS_PER_MILLION,
    MAX_PANEL_SIDE,
    WORSE_THAN_IV,
    Classification,
    Defect,
    DefectMap,
    allowed_counts,
)
from defectfix.errors import DefectMapError

MILLION = (1000, 1000)  # 1e6 pixels: allowed counts equal the table
PROTOTYPE = (1280, 720)  # Sony ECX332A, 921,600 pixels
RANK = {name: i for i, name in enumerate(ISO_CLASSES + (WORSE_THAN_IV,))}


def isolated_positions(n, *, start=0, spacing=5, width=1000):
    """n pixels on a grid `spacing` apart (5 > 4: never neighbours)."""
    per_row = width // spacing
    return [((i % per_row) * spacing, (i // per_row) * spacing) for i in range(start, start + n)]


def hot(n, **kw):
    return [Defect.hot(x, y) for x, y in isolated_positions(n, **kw)]


def dead(n, **kw):
    return [Defect.dead(x, y) for x, y in isolated_positions(n, **kw)]


def stuck(n, **kw):
    positions = isolated_positions(n, **kw)
    return [Defect.stuck(x, y, i % 3, i % 2) for i, (x, y) in enumerate(positions)]


def classify(defects, size=MILLION):
    return DefectMap(*size, defects).classify()


def brute_force_clusters(points):
    """Connected groups of size >= 2, neighbours when max(|dx|, |dy|) <= 4 (union-find)."""
    parent = list(range(len(points)))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, (xi, yi) in enumerate(points):
        for j in range(i):
            xj, yj = points[j]
            if abs(xi - xj) <= 4 and abs(yi - yj) <= 4:
                parent[find(i)] = find(j)
    sizes = {}
    for i in range(len(points)):
        sizes[find(i)] = sizes.get(find(i), 0) + 1
    return sum(1 for s in sizes.values() if s >= 2)


# ---- limits -----------------------------------------------------------------------------------


def test_limits_table_is_design_md():
    # DESIGN.md, "ISO 13406-2" table.
    assert ISO_LIMITS_PER_MILLION == {
        "I": dict(type1=0, type2=0, type3=0, clusters_type12=0, clusters_type3=0),
        "II": dict(type1=2, type2=2, type3=5, clusters_type12=0, clusters_type3=2),
        "III": dict(type1=5, type2=15, type3=50, clusters_type12=0, clusters_type3=5),
        "IV": dict(type1=50, type2=150, type3=500, clusters_type12=5, clusters_type3=50),
    }


def test_allowed_counts_scale_with_pixels():
    assert allowed_counts("IV", 10**6) == ISO_LIMITS_PER_MILLION["IV"]
    prototype = allowed_counts("II", 1280 * 720)
    assert prototype["type1"] == pytest.approx(1.8432)
    assert prototype["type3"] == pytest.approx(4.608)
    assert allowed_counts("iv", 2 * 10**6)["type2"] == 300.0


@pytest.mark.parametrize("bad", ["V", "", None, 4])
def test_allowed_counts_rejects_unknown_class(bad):
    with pytest.raises(DefectMapError, match="unknown ISO 13406-2 class"):
        allowed_counts(bad, 100)


def test_allowed_counts_rejects_bad_pixels():
    with pytest.raises(DefectMapError, match="pixels must be a positive integer"):
        allowed_counts("I", 0)


# ---- class boundaries on 1e6 pixels --------------------------------------------------------


@pytest.mark.parametrize(
    ("make", "count", "expected"),
    [
        (hot, 0, "I"),
        (hot, 1, "II"), (hot, 2, "II"), (hot, 3, "III"), (hot, 5, "III"),
        (hot, 6, "IV"), (hot, 50, "IV"), (hot, 51, WORSE_THAN_IV),
        (dead, 2, "II"), (dead, 3, "III"), (dead, 15, "III"),
        (dead, 16, "IV"), (dead, 150, "IV"), (dead, 151, WORSE_THAN_IV),
        (stuck, 5, "II"), (stuck, 6, "III"), (stuck, 50, "III"),
        (stuck, 51, "IV"), (stuck, 500, "IV"), (stuck, 501, WORSE_THAN_IV),
    ],
)
def test_class_boundaries_per_type(make, count, expected):
    result = classify(make(count))
    assert result.iso_class == expected
    assert result.counts["clusters_type12"] == result.counts["clusters_type3"] == 0


def test_mixed_types_take_the_worst_column():
    # 2 hot (II), 2 dead (II), 5 stuck (II) -> II; one more stuck -> III.
    defects = hot(2) + dead(2, start=2) + stuck(5, start=4)
    assert classify(defects).iso_class == "II"
    assert classify(defects + stuck(1, start=9)).iso_class == "III"


def test_two_dead_pixels_4_apart_are_a_cluster():
    result = classify([Defect.dead(100, 100), Defect.dead(104, 104)])
    assert result.counts["clusters_type12"] == 1
    assert result.counts["type2"] == 2  # alone this would be class II
    assert result.iso_class == "IV"  # II and III allow no type 1/2 cluster, IV allows 5


@pytest.mark.parametrize("second", [(105, 100), (100, 105), (104, 105), (95, 95)])
def test_defects_5_apart_are_no_cluster(second):
    result = classify([Defect.dead(100, 100), Defect.dead(*second)])
    assert result.counts["clusters_type12"] == 0
    assert result.iso_class == "II"


def test_chain_of_three_is_one_cluster():
    chain = [Defect.dead(100, 100), Defect.hot(104, 100), Defect.dead(108, 100)]
    result = classify(chain)
    assert result.counts["clusters_type12"] == 1  # first and last are 8 apart
    assert result.iso_class == "IV"


def test_type12_cluster_allowance_of_class_iv():
    def pairs(n):
        return [Defect.dead(x + dx, y) for x, y in isolated_positions(n, spacing=20)
                for dx in (0, 3)]

    assert classify(pairs(5)).counts["clusters_type12"] == 5
    assert classify(pairs(5)).iso_class == "IV"
    assert classify(pairs(6)).iso_class == WORSE_THAN_IV
    assert "class IV: type 1/2 cluster count 6 > allowed 5" in classify(pairs(6)).reasons


def test_type3_clusters():
    def pairs(n):
        return [Defect.stuck(x + dx, y, 1, 0) for x, y in isolated_positions(n, spacing=20)
                for dx in (0, 2)]

    one = classify(pairs(1))
    assert one.counts["clusters_type3"] == 1
    assert one.counts["clusters_type12"] == 0
    assert one.iso_class == "II"  # II allows 2 type 3 clusters
    assert classify(pairs(5)).iso_class == "III"  # 10 stuck, 5 clusters
    six = classify(pairs(6))  # 12 stuck (<= 50) but 6 clusters > 5
    assert six.iso_class == "IV"
    assert six.reasons[-1] == "class III: type 3 cluster count 6 > allowed 5"


def test_two_stuck_sub_pixels_of_one_pixel_are_a_cluster():
    result = classify([Defect.stuck(7, 7, 0, 1), Defect.stuck(7, 7, 2, 0)])
    assert result.counts["type3"] == 2
    assert result.counts["clusters_type3"] == 1


def test_type3_next_to_type1_is_no_cluster():
    result = classify([Defect.hot(10, 10), Defect.stuck(11, 11, 0, 1)])
    assert result.counts["clusters_type12"] == result.counts["clusters_type3"] == 0
    assert result.iso_class == "II"


def test_scaling_on_the_prototype_panel():
    result = classify(hot(1), PROTOTYPE)
    assert result.allowed["II"]["type1"] == pytest.approx(1.8432)
    assert result.iso_class == "II"
    assert classify(hot(2), PROTOTYPE).iso_class == "III"  # 2 > 1.8432


def test_reasons_name_the_failing_count():
    result = classify(stuck(12), PROTOTYPE)  # allowed 4.608 (II), 46.08 (III)
    assert result.iso_class == "III"
    assert result.reasons == [
        "class I: type 3 count 12 > allowed 0",
        "class II: type 3 count 12 > allowed 4.61",
    ]
    assert classify([]).reasons == []


def test_classification_to_dict_is_json():
    result = classify(hot(3) + stuck(2, start=3))
    data = json.loads(json.dumps(result.to_dict()))
    assert data["iso_class"] == "III"
    assert data["counts"] == dict(type1=3, type2=0, type3=2, clusters_type12=0, clusters_type3=0)
    assert data["allowed"]["IV"]["type3"] == 500.0
    assert data["pixels"] == 10**6
    assert isinstance(result, Classification)


def test_counts():
    dm = DefectMap(50, 50, hot(2, width=50) + dead(3, start=2, width=50)
                   + stuck(4, start=5, width=50))
    assert dm.counts() == {"type1": 2, "type2": 3, "type3": 4}


def test_clusters_match_brute_force_on_a_dense_random_map():
    dm = DefectMap.simulate(120, 80, density_multiplier=100, seed=5)
    c = dm.classify().counts
    whole = [(d.x, d.y) for d in dm.defects if d.type != 3]
    subs = [(d.x, d.y) for d in dm.defects if d.type == 3]
    assert c["clusters_type12"] == brute_force_clusters(whole) > 0
    assert c["clusters_type3"] == brute_force_clusters(subs) > 0


# ---- construction and validation --------------------------------------------------------------


def test_defects_are_stored_in_raster_order_and_normalised():
    a = DefectMap(10, 10, [Defect(5, 5, 3, "b", 1), Defect(1, 2, 1, state=1), Defect(0, 9, 2)])
    b = DefectMap(10, 10, [Defect(0, 9, 2), Defect(1, 2, 1), Defect(5, 5, 3, 2, 1)])
    assert a == b
    assert [(d.x, d.y) for d in a.defects] == [(1, 2), (5, 5), (0, 9)]
    assert a.defects[1] == Defect(5, 5, 3, 2, 1)
    assert a.defects[0].state is None


def test_numpy_integers_are_accepted():
    dm = DefectMap(np.int64(4), 4, [Defect(np.int32(1), np.int64(2), np.uint8(3), 0, np.int8(1))])
    assert dm.defects[0] == Defect(1, 2, 3, 0, 1)
    assert type(dm.defects[0].x) is int and type(dm.width) is int


@pytest.mark.parametrize(
    ("defect", "message"),
    [
        (Defect(1280, 0, 1), r"defect #1: x=1280 out of range 0\.\.1279 for a 1280 x 720 panel"),
        (Defect(-1, 0, 2), r"defect #1: x=-1 out of range 0\.\.1279"),
        (Defect(0, 720, 2), r"defect #1: y=720 out of range 0\.\.719 for a 1280 x 720 panel"),
        (Defect(0, 0, 4), r"defect #1: type=4 is not an ISO 13406-2 defect type"),
        (Defect(0, 0, 0), r"defect #1: type=0 is not"),
        (Defect(0, 0, 3, 3, 1), r"defect #1: channel=3 is not a channel"),
        (Defect(0, 0, 3, "x", 1), r"defect #1: channel='x' is not a channel"),
        (Defect(0, 0, 3, None, 1), r"defect #1: channel=None is not a channel"),
        (Defect(0, 0, 3, 1, 2), r"defect #1: state=2 is not a state"),
        (Defect(0, 0, 3, 1, None), r"defect #1: state=None is not a state"),
        (Defect(0, 0, 1, 0), r"defect #1: channel=0 given for a type 1 \(hot\) defect"),
        (Defect(0, 0, 2, None, 1), r"defect #1: state=1 contradicts type 2"),
        (Defect(0.5, 0, 1), r"defect #1: x must be an integer, got 0\.5 \(float\)"),
        (Defect(True, 0, 1), r"defect #1: x must be an integer"),
        ((0, 0, 1), r"defect #1: expected a Defect, got tuple"),
    ],
)
def test_invalid_entries_name_index_and_value(defect, message):
    with pytest.raises(DefectMapError, match=message):
        DefectMap(1280, 720, [Defect.hot(5, 5), defect])


@pytest.mark.parametrize(
    ("defects", "message"),
    [
        ([Defect.stuck(3, 4, 1, 0), Defect.stuck(3, 4, 1, 1)],
         r"defect #1: sub-pixel x=3, y=4, channel g is already taken by defect #0"),
        ([Defect.dead(3, 4), Defect.stuck(3, 4, 2, 1)],
         r"defect #1: sub-pixel x=3, y=4, channel b is already taken by defect #0 \(type 2\)"),
        ([Defect.stuck(3, 4, 0, 1), Defect.hot(9, 9), Defect.hot(3, 4)],
         r"defect #2: sub-pixel x=3, y=4, channel r is already taken by defect #0"),
        ([Defect.hot(3, 4), Defect.hot(3, 4)], r"defect #1: .* taken by defect #0"),
    ],
)
def test_duplicate_sub_pixels(defects, message):
    with pytest.raises(DefectMapError, match=message):
        DefectMap(10, 10, defects)


def test_reported_duplicate_is_the_first_in_input_order():
    defects = [Defect.hot(1, 1), Defect.hot(5, 5), Defect.dead(5, 5), Defect.dead(1, 1)]
    with pytest.raises(DefectMapError, match=r"defect #2: .* defect #1 "):
        DefectMap(10, 10, defects)


def test_different_channels_of_one_pixel_are_allowed():
    dm = DefectMap(10, 10, [Defect.stuck(3, 4, c, 1) for c in range(3)])
    assert dm.counts()["type3"] == 3


@pytest.mark.parametrize(("width", "height"), [(0, 10), (10, -1), (10.0, 10), (True, 3)])
def test_bad_panel_size(width, height):
    with pytest.raises(DefectMapError, match=r"(width|height) must be a positive integer"):
        DefectMap(width, height, [])


def test_defects_must_be_iterable():
    with pytest.raises(DefectMapError, match="defects must be a sequence of Defect"):
        DefectMap(10, 10, 5)


# ---- fixed arrays -------------------------------------------------------------------------------


def loop_arrays(dm):
    """Independent reference: the arrays built one defect at a time."""
    mask = np.zeros((dm.height, dm.width, 3), bool)
    values = np.zeros((dm.height, dm.width, 3), np.float32)
    for d in dm.defects:
        if d.type == 1:
            mask[d.y, d.x, :] = True
            values[d.y, d.x, :] = 1.0
        elif d.type == 2:
            mask[d.y, d.x, :] = True
        else:
            mask[d.y, d.x, d.channel] = True
            values[d.y, d.x, d.channel] = d.state
    return mask, values


def test_fixed_arrays_small_map():
    dm = DefectMap(4, 3, [Defect.hot(0, 0), Defect.dead(3, 2), Defect.stuck(1, 2, "g", 1),
                          Defect.stuck(2, 0, 2, 0)])
    mask, values = dm.fixed_mask, dm.fixed_values
    assert mask.shape == values.shape == (3, 4, 3)
    assert mask.dtype == bool and values.dtype == np.float32
    assert mask[0, 0].all() and (values[0, 0] == 1).all()  # hot: row y=0, column x=0
    assert mask[2, 3].all() and (values[2, 3] == 0).all()  # dead
    assert mask[2, 1].tolist() == [False, True, False] and values[2, 1, 1] == 1
    assert mask[0, 2].tolist() == [False, False, True] and values[0, 2, 2] == 0
    assert mask.sum() == 8 and values.sum() == 4


def test_fixed_arrays_are_cached_and_read_only():
    dm = DefectMap(4, 3, [Defect.hot(0, 0)])
    mask = dm.fixed_mask
    with pytest.raises(ValueError, match="read-only"):
        mask[:] = False
    with pytest.raises(ValueError, match="read-only"):
        dm.fixed_values[0, 0, 0] = 0.5
    assert dm.fixed_mask[0, 0].all()
    assert dm.fixed_mask is mask and dm.fixed_values is dm.fixed_values
    changed = mask.copy()
    changed[:] = False
    assert dm.fixed_mask[0, 0].all() and (dm.fixed_values[0, 0] == 1).all()


def test_pickle_drops_the_array_cache_and_stays_read_only():
    import pickle

    dm = DefectMap.simulate(320, 180, density_multiplier=10, seed=3)
    bare = len(pickle.dumps(dm))
    dm.fixed_mask, dm.fixed_values  # fill the cache (320 * 180 * 3 * 5 bytes = 864 kB)
    data = pickle.dumps(dm)
    assert len(data) == bare
    again = pickle.loads(data)
    assert again == dm
    np.testing.assert_array_equal(again.fixed_mask, dm.fixed_mask)
    np.testing.assert_array_equal(again.fixed_values, dm.fixed_values)
    assert not again.fixed_mask.flags.writeable
    assert not any(column.flags.writeable for column in again._columns.values())


# ---- simulate -----------------------------------------------------------------------------------


def test_simulate_is_reproducible_and_seed_dependent():
    a = DefectMap.simulate(*PROTOTYPE, density_multiplier=10, seed=3)
    b = DefectMap.simulate(*PROTOTYPE, density_multiplier=10, seed=3)
    c = DefectMap.simulate(*PROTOTYPE, density_multiplier=10, seed=4)
    assert a == b
    assert a != c
    assert a.counts() == c.counts()
    i1 = DefectMap.simulate(*PROTOTYPE, iso_class="IV", seed=1, clusters=3)
    assert i1 == DefectMap.simulate(*PROTOTYPE, iso_class="IV", seed=1, clusters=3)
    assert i1 != DefectMap.simulate(*PROTOTYPE, iso_class="IV", seed=2, clusters=3)


@pytest.mark.parametrize(
    ("multiplier", "expected"),
    # round(limit_IV * multiplier * 921600 / 1e6), computed by hand:
    # 10: 460.8 -> 461, 1382.4 -> 1382, 4608; 100: 4608, 13824, 46080.
    [(10, (461, 1382, 4608)), (100, (4608, 13824, 46080)), (0, (0, 0, 0))],
)
def test_simulate_density_counts(multiplier, expected):
    dm = DefectMap.simulate(*PROTOTYPE, density_multiplier=multiplier, seed=0)
    assert tuple(dm.counts().values()) == expected
    channels = np.array([d.channel for d in dm.defects if d.type == 3])
    if multiplier:
        # uniform channel and state: each of 3 channels near 1/3 of the stuck sub-pixels
        assert np.all(np.abs(np.bincount(channels, minlength=3) / channels.size - 1 / 3) < 0.05)
        states = np.array([d.state for d in dm.defects if d.type == 3])
        assert abs(states.mean() - 0.5) < 0.05
    if multiplier == 100:
        assert dm.classify().iso_class == WORSE_THAN_IV


def test_simulate_density_positions_are_distinct_pixels():
    dm = DefectMap.simulate(*PROTOTYPE, density_multiplier=10, seed=0)
    assert len({(d.x, d.y) for d in dm.defects}) == len(dm.defects)


@pytest.mark.parametrize("size", [PROTOTYPE, MILLION])
@pytest.mark.parametrize("iso_class", ISO_CLASSES)
def test_simulate_iso_class_classifies_as_that_class(iso_class, size):
    dm = DefectMap.simulate(*size, iso_class=iso_class, seed=11)
    result = dm.classify()
    assert result.iso_class == iso_class
    pixels = size[0] * size[1]
    for key in ("type1", "type2", "type3"):
        assert result.counts[key] == math.floor(ISO_LIMITS_PER_MILLION[iso_class][key]
                                                * pixels / 1e6)
    assert result.counts["clusters_type12"] == result.counts["clusters_type3"] == 0


def test_simulate_iso_class_on_prototype_counts():
    # floor(50 * 0.9216), floor(150 * 0.9216), floor(500 * 0.9216)
    assert DefectMap.simulate(*PROTOTYPE, iso_class="IV").counts() == {
        "type1": 46, "type2": 138, "type3": 460}


def test_simulate_extra_clusters():
    base = DefectMap.simulate(*MILLION, iso_class="III", seed=2)
    dm = DefectMap.simulate(*MILLION, iso_class="III", seed=2, clusters=4)
    # the pairs are part of the class's most, not added to it: the map stays class III
    assert dm.counts() == base.counts() and dm.classify().iso_class == "III"
    c = dm.classify().counts
    assert c["clusters_type12"] + c["clusters_type3"] == 4
    whole = [(d.x, d.y) for d in dm.defects if d.type != 3]
    subs = [(d.x, d.y) for d in dm.defects if d.type == 3]
    assert brute_force_clusters(whole) + brute_force_clusters(subs) == 4
    dense = DefectMap.simulate(200, 100, density_multiplier=10, seed=0, clusters=5)
    plain = DefectMap.simulate(200, 100, density_multiplier=10, seed=0)
    assert len(dense.defects) == len(plain.defects) + 10


def test_simulate_fixed_arrays_match_a_loop():
    dm = DefectMap.simulate(*PROTOTYPE, density_multiplier=10, seed=7)
    mask, values = loop_arrays(dm)
    np.testing.assert_array_equal(dm.fixed_mask, mask)
    np.testing.assert_array_equal(dm.fixed_values, values)
    counts = dm.counts()
    full = dm.fixed_mask.all(axis=2)
    assert np.count_nonzero(full & (dm.fixed_values == 1).all(axis=2)) == counts["type1"]
    assert np.count_nonzero(full & (dm.fixed_values == 0).all(axis=2)) == counts["type2"]
    assert dm.fixed_mask.sum() == 3 * (counts["type1"] + counts["type2"]) + counts["type3"]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({}, "exactly one of iso_class and density_multiplier"),
        ({"iso_class": "II", "density_multiplier": 1}, "exactly one"),
        ({"iso_class": "V"}, "unknown ISO 13406-2 class 'V'"),
        ({"density_multiplier": -1}, "density_multiplier must be a finite number >= 0"),
        ({"density_multiplier": float("nan")}, "density_multiplier must be"),
        ({"density_multiplier": 10, "clusters": -1}, "clusters must be a non-negative integer"),
        ({"density_multiplier": 2000}, "do not fit on a 100 x 100 panel"),
    ],
)
def test_simulate_errors(kwargs, message):
    with pytest.raises(DefectMapError, match=message):
        DefectMap.simulate(100, 100, **kwargs)


# ---- from_arrays ---------------------------------------------------------------------------------


def test_from_arrays_round_trip():
    dm = DefectMap.simulate(*PROTOTYPE, density_multiplier=10, seed=1, clusters=2)
    assert DefectMap.from_arrays(dm.fixed_mask, dm.fixed_values) == dm


def test_from_arrays_combinations():
    mask = np.zeros((2, 3, 3), bool)
    values = np.zeros((2, 3, 3), np.float32)
    mask[0, 0] = True
    values[0, 0] = 1  # hot
    mask[0, 1] = True  # dead
    mask[1, 2, [0, 2]] = True
    values[1, 2, 2] = 1  # two channels -> two type 3
    mask[1, 0] = True
    values[1, 0] = [1, 0, 1]  # mixed three -> three type 3
    dm = DefectMap.from_arrays(mask.astype(np.uint8), values)
    assert dm.defects == (
        Defect.hot(0, 0), Defect.dead(1, 0),
        Defect.stuck(0, 1, 0, 1), Defect.stuck(0, 1, 1, 0), Defect.stuck(0, 1, 2, 1),
        Defect.stuck(2, 1, 0, 0), Defect.stuck(2, 1, 2, 1),
    )
    values[0, 2, 0] = 0.5  # not fixed: ignored
    assert DefectMap.from_arrays(mask, values) == dm


def test_from_arrays_errors():
    mask = np.zeros((2, 3, 3), bool)
    values = np.zeros((2, 3, 3), np.float32)
    mask[1, 2, 1] = True
    values[1, 2, 1] = 0.5
    with pytest.raises(DefectMapError, match=r"fixed value 0\.5 at x=2, y=1, channel g"):
        DefectMap.from_arrays(mask, values)
    with pytest.raises(DefectMapError, match=r"fixed_mask must have shape \(H, W, 3\)"):
        DefectMap.from_arrays(mask[..., :2], values[..., :2])
    with pytest.raises(DefectMapError, match="fixed_values has shape"):
        DefectMap.from_arrays(mask, values[:1])
    with pytest.raises(DefectMapError, match="fixed_mask must be boolean"):
        DefectMap.from_arrays(mask * 2, values)


# ---- files ---------------------------------------------------------------------------------------


SAMPLE = DefectMap(40, 30, [Defect.hot(0, 0), Defect.dead(39, 29), Defect.stuck(5, 6, 2, 1),
                            Defect.stuck(5, 6, 0, 0), Defect.stuck(20, 1, 1, 1)])


@pytest.mark.parametrize("suffix", [".json", ".csv", ".png", ".PNG"])
def test_file_round_trip(tmp_path, suffix):
    path = tmp_path / f"map{suffix}"
    SAMPLE.write(path)
    assert DefectMap.read(path) == SAMPLE
    assert DefectMap.read(str(path), width=40, height=30) == SAMPLE


@pytest.mark.parametrize("fmt", ["json", "csv", "png"])
def test_bytes_round_trip_simulated(fmt):
    dm = DefectMap.simulate(*PROTOTYPE, density_multiplier=10, seed=9, clusters=3)
    assert DefectMap.from_bytes(dm.to_bytes(fmt), fmt) == dm


def test_json_layout():
    data = json.loads(SAMPLE.to_bytes("json"))
    assert data["format"] == "defectfix-defect-map" and data["version"] == 1
    assert (data["width"], data["height"]) == (40, 30)
    assert data["defects"][0] == {"x": 0, "y": 0, "type": 1}
    assert {"x": 20, "y": 1, "type": 3, "channel": "g", "state": 1} in data["defects"]
    assert DefectMap.from_json_dict(SAMPLE.to_json_dict()) == SAMPLE
    empty = DefectMap(3, 3)
    assert DefectMap.from_bytes(empty.to_bytes("json"), "json") == empty


def test_json_accepts_integer_channels_and_no_format_key():
    data = {"width": 4, "height": 4, "defects": [{"x": 1, "y": 1, "type": 3, "channel": 2,
                                                  "state": 0}]}
    assert DefectMap.from_json_dict(data).defects == (Defect.stuck(1, 1, 2, 0),)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"width": 4,', r"<bytes>: malformed JSON: .* line 1 column"),
        ("[1, 2]", "must be a JSON object, got list"),
        ('{"height": 4, "defects": []}', "missing key 'width'"),
        ('{"width": 4, "height": 4}', "missing key 'defects'"),
        ('{"width": "4", "height": 4, "defects": []}', "'width' must be a positive integer"),
        ('{"width": 4, "height": 4, "defects": {}}', "'defects' must be a list"),
        ('{"width": 4, "height": 4, "defects": [{"x": 1, "type": 1}]}',
         "defect #0: missing key 'y'"),
        ('{"width": 4, "height": 4, "defects": [{"x": 1, "y": 1, "type": 3, "state": 1}]}',
         "defect #0: missing key 'channel' of a type 3 defect"),
        ('{"width": 4, "height": 4, "defects": [{"x": 1, "y": 1, "type": 1}, '
         '{"x": 1.5, "y": 1, "type": 1}]}', r"defect #1: x must be an integer, got 1\.5"),
        ('{"width": 4, "height": 4, "defects": [{"x": 4, "y": 1, "type": 1}]}',
         r"defect #0: x=4 out of range 0\.\.3 for a 4 x 4 panel"),
        ('{"width": 4, "height": 4, "defects": [3]}', "defect #0: expected an object"),
        ('{"format": "other", "width": 4, "height": 4, "defects": []}', "'format' is 'other'"),
        ('{"version": 2, "width": 4, "height": 4, "defects": []}', "'version' 2 is not supported"),
    ],
)
def test_json_errors(text, message):
    with pytest.raises(DefectMapError, match=message):
        DefectMap.from_bytes(text.encode(), "json")


def test_json_size_mismatch(tmp_path):
    path = tmp_path / "m.json"
    SAMPLE.write(path)
    with pytest.raises(DefectMapError, match="map is for a 40 x 30 panel but width=41"):
        DefectMap.read(path, width=41)


def test_csv_layout_and_size_arguments():
    text = SAMPLE.to_bytes("csv").decode()
    lines = text.splitlines()
    assert lines[:3] == ["# width=40", "# height=30", "x,y,type,channel,state"]
    assert "0,0,1,," in lines and "5,6,3,b,1" in lines
    bare = "x,y,type,channel,state\n1,2,1,,\n3,4,3,R,0\n"
    dm = DefectMap.from_bytes(bare, "csv", width=10, height=5)
    assert dm.defects == (Defect.hot(1, 2), Defect.stuck(3, 4, 0, 0))
    # arguments override the comment lines
    assert DefectMap.from_bytes("# width=2\n# height=2\n" + bare, "csv", width=10,
                                height=5) == dm


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("x,y,type,channel,state\n1,2,1,,\n", "does not give the panel width and height: pass "
                                              "width= and height="),
        ("# width=10\nx,y,type,channel,state\n", "does not give the panel height"),
        ("# width=10\n# height=10\nx,y,kind\n", "line 3: expected the header"),
        ("# width=10\n# height=10\n", "no CSV header line"),
        ("# width=10\n# height=10\nx,y,type,channel,state\n1,2,1,,\n1,2\n",
         r"line 5: expected 5 fields .* got 2: '1,2'"),
        ("# width=10\n# height=10\nx,y,type,channel,state\n\n1,a,1,,\n",
         "line 5: y='a' is not an integer"),
        ("# width=10\n# height=10\nx,y,type,channel,state\n1,1,3,q,1\n",
         "line 4: channel='q' is not r, g, b"),
        ("# width=10\n# height=10\nx,y,type,channel,state\n1,1,1,,\n# c\n10,1,1,,\n",
         r"line 6: defect #1: x=10 out of range 0\.\.9 for a 10 x 10 panel"),
        ("# width=10\n# height=10\nx,y,type,channel,state\n1,1,3,g,\n",
         "line 4: defect #0: state=None is not a state"),
        ("# width=abc\nx,y,type,channel,state\n", "line 1: width='abc' is not an integer"),
        ("# width=4\n# width=5\nx,y,type,channel,state\n", "line 2: width=5 contradicts"),
    ],
)
def test_csv_errors(text, message):
    with pytest.raises(DefectMapError, match=message):
        DefectMap.from_bytes(text.encode(), "csv")


def test_csv_error_names_the_file(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("# width=10\n# height=10\nx,y,type,channel,state\n1,1,9,,\n")
    with pytest.raises(DefectMapError, match=r"bad\.csv: line 4: defect #0: type=9"):
        DefectMap.read(path)


def test_png_layout():
    image = iio.imread(SAMPLE.to_bytes("png"), extension=".png")
    assert image.shape == (30, 40, 3) and image.dtype == np.uint8
    assert image[0, 0].tolist() == [255, 255, 255]  # hot
    assert image[29, 39].tolist() == [0, 0, 0]  # dead
    assert image[6, 5].tolist() == [0, 128, 255]  # two stuck sub-pixels at x=5, y=6
    assert image[1, 20].tolist() == [128, 255, 128]
    assert np.count_nonzero(image != 128) == 3 + 3 + 2 + 1


def test_png_rgba_is_accepted(tmp_path):
    image = np.full((3, 4, 4), 128, np.uint8)
    image[..., 3] = 255
    image[2, 1, 0] = 255
    path = tmp_path / "m.png"
    iio.imwrite(path, image)
    assert DefectMap.read(path).defects == (Defect.stuck(1, 2, 0, 1),)


def test_png_wrong_size(tmp_path):
    path = tmp_path / "m.png"
    SAMPLE.write(path)
    message = "the mask is 40 x 30 pixels but the panel is 1280 x 720"
    with pytest.raises(DefectMapError, match=message):
        DefectMap.read(path, width=1280, height=720)


def test_png_non_mask_value(tmp_path):
    image = np.full((3, 4, 3), 128, np.uint8)
    image[2, 1, 1] = 37
    path = tmp_path / "photo.png"
    iio.imwrite(path, image)
    with pytest.raises(DefectMapError,
                       match=r"photo\.png' is not a defect mask: found value 37 at x=1, y=2, "
                             r"channel g"):
        DefectMap.read(path)


def test_png_grayscale_is_not_a_mask(tmp_path):
    path = tmp_path / "gray.png"
    iio.imwrite(path, np.full((3, 4), 128, np.uint8))
    with pytest.raises(DefectMapError, match=r"gray\.png' is not a defect mask: .*grayscale"):
        DefectMap.read(path)


def test_png_garbage_bytes():
    with pytest.raises(DefectMapError, match="is not a PNG file"):
        DefectMap.from_bytes(b"not a png", "png")


@pytest.mark.parametrize("name", ["map.txt", "map", "map.json.gz"])
def test_unknown_suffix(tmp_path, name):
    message = r"unsupported defect map suffix .*\.json, \.csv, \.png"
    with pytest.raises(DefectMapError, match=message):
        DefectMap.read(tmp_path / name)
    with pytest.raises(DefectMapError, match="unsupported defect map suffix"):
        SAMPLE.write(tmp_path / name)


def test_unknown_format():
    with pytest.raises(DefectMapError, match="unknown defect map format 'xml'"):
        DefectMap.from_bytes(b"", "xml")


def test_unreadable_file(tmp_path):
    missing = tmp_path / "missing.json"
    with pytest.raises(DefectMapError, match=r"cannot read defect map '.*missing\.json'"):
        DefectMap.read(missing)
    directory = tmp_path / "dir.csv"
    directory.mkdir()
    with pytest.raises(DefectMapError, match=r"cannot read defect map '.*dir\.csv'"):
        DefectMap.read(directory)
    with pytest.raises(DefectMapError, match="cannot write defect map"):
        SAMPLE.write(tmp_path / "no" / "such" / "dir.json")


def test_non_utf8_text():
    with pytest.raises(DefectMapError, match="not UTF-8 text"):
        DefectMap.from_bytes(b"\xff\xfe\x00", "csv")


# ---- performance ---------------------------------------------------------------------------------


@pytest.mark.parametrize("side", [MAX_PANEL_SIDE + 1, 2**63 + 5, 10**20])
def test_huge_panel_size_is_a_clear_error_not_an_overflow(side):
    # Issue 14 item 2: width > 2^63 with two defects overflowed the int64 duplicate check.
    two = [Defect.hot(0, 0), Defect.dead(1, 0)]
    for size in ((side, 10), (10, side)):
        with pytest.raises(DefectMapError, match="largest supported panel side"):
            DefectMap(*size, two)
    with pytest.raises(DefectMapError, match="largest supported panel side"):
        DefectMap.from_bytes(f"# width={side}\n# height=10\nx,y,type,channel,state\n0,0,1,,\n1,0,2,,\n", "csv")
    with pytest.raises(DefectMapError, match="largest supported panel side"):
        DefectMap.from_json_dict({"width": side, "height": 10, "defects": [{"x": 0, "y": 0, "type": 1}]})
    with pytest.raises(DefectMapError, match="largest supported panel side"):
        DefectMap.simulate(side, 10, density_multiplier=1)


def test_largest_panel_side_still_works_and_duplicates_are_found_there():
    side = MAX_PANEL_SIDE
    far = DefectMap(side, side, [Defect.hot(side - 1, side - 1), Defect.stuck(side - 2, side - 1, "b", 1)])
    assert far.counts() == {"type1": 1, "type2": 0, "type3": 1}
    with pytest.raises(DefectMapError, match="already taken by defect #0"):
        DefectMap(side, side, [Defect.hot(side - 1, side - 1), Defect.stuck(side - 1, side - 1, "b", 1)])


def test_deeply_nested_json_is_a_clear_error():
    with pytest.raises(DefectMapError, match="nested too deeply"):
        DefectMap.from_bytes(b"[" * 100_000, "json")


def test_100x_class_iv_on_the_prototype_is_fast():
    import time

    start = time.perf_counter()
    dm = DefectMap.simulate(*PROTOTYPE, density_multiplier=100, seed=0)
    result = dm.classify()
    elapsed = time.perf_counter() - start
    assert len(dm.defects) == 64512
    assert result.counts["clusters_type12"] > 0
    assert elapsed < 5.0  # about 0.3 s on a laptop; generous for loaded CI machines


# ---- properties ----------------------------------------------------------------------------------


@st.composite
def panels_and_defects(draw, max_width, max_height, max_defects=25):
    width = draw(st.integers(1, max_width))
    height = draw(st.integers(1, max_height))
    raw = draw(st.lists(
        st.tuples(st.integers(0, width - 1), st.integers(0, height - 1), st.sampled_from([1, 2, 3]),
                  st.integers(0, 2), st.integers(0, 1)),
        max_size=max_defects,
    ))
    taken, defects = set(), []
    for x, y, kind, channel, state in raw:  # drop entries that would share a sub-pixel
        subs = {(x, y, c) for c in range(3)} if kind != 3 else {(x, y, channel)}
        if subs & taken or (kind != 3 and any((x, y, c) in taken for c in range(3))):
            continue
        taken |= subs
        defects.append(Defect(x, y, kind) if kind != 3 else Defect(x, y, kind, channel, state))
    return width, height, defects


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(panels_and_defects(max_width=120, max_height=150))
def test_property_adding_a_defect_never_improves_the_class(case):
    # Panels below 20,000 pixels: every cluster allowance is < 1, so a map with a cluster
    # fails that column whatever its cluster count, and counts only grow as defects are
    # added. (On larger panels a defect bridging two clusters lowers the cluster count; see
    # DefectMap.classify, Notes.)
    width, height, defects = case
    ranks = [RANK[DefectMap(width, height, defects[:k]).classify().iso_class]
             for k in range(len(defects) + 1)]
    assert ranks == sorted(ranks)


@settings(max_examples=60, deadline=None)
@given(panels_and_defects(max_width=300, max_height=300, max_defects=40))
def test_property_classify_matches_brute_force(case):
    width, height, defects = case
    result = DefectMap(width, height, defects).classify()
    whole = [(d.x, d.y) for d in defects if d.type != 3]
    subs = [(d.x, d.y) for d in defects if d.type == 3]
    assert result.counts["clusters_type12"] == brute_force_clusters(whole)
    assert result.counts["clusters_type3"] == brute_force_clusters(subs)
    assert result.counts["type1"] + result.counts["type2"] == len(whole)
    # independent class rule: best class whose every limit holds
    expected = WORSE_THAN_IV
    for name in ISO_CLASSES:
        limits = allowed_counts(name, width * height)
        if all(result.counts[key] <= limits[key] for key in limits):
            expected = name
            break
    assert result.iso_class == expected
    # the arrays survive a from_arrays round trip (the defect list may not: three stuck
    # sub-pixels of one pixel at the same value read back as one type 1 or 2 defect)
    mask, values = loop_arrays(DefectMap(width, height, defects))
    again = DefectMap.from_arrays(mask, values)
    np.testing.assert_array_equal(again.fixed_mask, mask)
    np.testing.assert_array_equal(again.fixed_values, values)


# ---- the whole-list (vectorised) readers against the per-entry check ---------------------------
#
# DefectMap.from_columns, the constructor and the JSON / CSV readers check a whole entry list with
# NumPy and fall back to the per-entry check only when that fails. The oracle here is the
# per-entry path itself (the fast checks switched off) plus the normal form written out by hand.

CHANNEL_FORMS = {0: (0, "r", "R", " r ", "0"), 1: (1, "g", "G", "g ", "1"), 2: (2, "b", "B", " 2")}
"""Every accepted spelling of each channel."""


def per_entry_only():
    """A context in which every reader takes the per-entry path."""
    from contextlib import ExitStack
    from unittest import mock

    from defectfix.defects import io as defects_io
    from defectfix.defects import model as defects_model

    stack = ExitStack()
    stack.enter_context(mock.patch.object(defects_model, "_normalise_columns", return_value=None))
    stack.enter_context(mock.patch.object(defects_io, "_json_columns", return_value=None))
    stack.enter_context(mock.patch.object(defects_io, "_csv_columns", return_value=None))
    return stack


@st.composite
def raw_entry_lists(draw, max_side=24, max_pixels=20):
    """(width, height, raw entries, normal form): valid entries of every type in every form.

    Each drawn pixel gets a hot or dead defect or stuck sub-pixels on some of its channels;
    fields take each accepted form (channel letters in any case and spacing, digit strings,
    NumPy integers, the implied state of a hot or dead pixel); the list is shuffled. The normal
    form is the (x, y, type, channel, state) tuples in raster order, written from the draw.
    """
    width, height = draw(st.integers(1, max_side)), draw(st.integers(1, max_side))
    pixels = draw(st.lists(st.tuples(st.integers(0, width - 1), st.integers(0, height - 1)),
                           max_size=max_pixels, unique=True))
    entries, normal = [], []
    # NumPy integers send a whole list down the per-entry path: only in some lists
    numpy_forms = draw(st.sampled_from([False, False, False, True]))
    as_int = st.sampled_from([int, int, np.int64, np.int32] if numpy_forms else [int])
    for x, y in pixels:
        kind = draw(st.sampled_from([1, 2, 3]))
        fx, fy = draw(as_int)(x), draw(as_int)(y)
        if kind != 3:
            state = draw(st.sampled_from([None, None, 1 if kind == 1 else 0]))
            entries.append((fx, fy, draw(as_int)(kind), None, state))
            normal.append((x, y, kind, None, None))
            continue
        channels = draw(st.sets(st.integers(0, 2), min_size=1))
        for channel in channels:
            state = draw(st.integers(0, 1))
            form = draw(st.sampled_from(CHANNEL_FORMS[channel]))
            entries.append((fx, fy, 3, form, draw(as_int)(state)))
            normal.append((x, y, 3, channel, state))
    order = draw(st.permutations(range(len(entries))))
    return width, height, [entries[i] for i in order], sorted(normal, key=lambda e: (e[1], e[0], e[3] or 0))


BAD_FIELDS = [
    ("x", lambda w, h: w), ("x", lambda w, h: -1), ("y", lambda w, h: h), ("x", lambda w, h: 1.0),
    ("x", lambda w, h: True), ("x", lambda w, h: "3"), ("type", lambda w, h: 4),
    ("type", lambda w, h: 0), ("type", lambda w, h: 3.0), ("channel", lambda w, h: 3),
    ("channel", lambda w, h: "x"), ("channel", lambda w, h: ""), ("channel", lambda w, h: True),
    ("channel", lambda w, h: 1.0), ("state", lambda w, h: 2), ("state", lambda w, h: "1"),
    ("state", lambda w, h: True), ("state", lambda w, h: -1), ("state", lambda w, h: 10**30),
    ("x", lambda w, h: 2**70),
]
"""A field and a bad value for it (out of range, wrong type, bool, float, text)."""


@st.composite
def maybe_bad_entry_lists(draw):
    """Raw entries, each possibly with a bad field, a hot/dead state contradiction, a channel on
    a hot/dead pixel, a missing type 3 channel or state, or a repeated entry."""
    width, height, entries, _ = draw(raw_entry_lists(max_side=12, max_pixels=10))
    entries = [list(e) for e in entries]
    names = ("x", "y", "type", "channel", "state")
    for _ in range(draw(st.sampled_from([0, 1, 1, 1, 2]))):
        if not entries:
            break
        i = draw(st.integers(0, len(entries) - 1))
        choice = draw(st.integers(0, len(BAD_FIELDS) + 3))
        if choice < len(BAD_FIELDS):
            name, bad = BAD_FIELDS[choice]
            entries[i][names.index(name)] = bad(width, height)
        elif choice == len(BAD_FIELDS):
            entries.append(list(entries[i]))  # the same sub-pixel twice
        elif choice == len(BAD_FIELDS) + 1:
            entries[i][3] = 0  # a channel on a hot or dead pixel, or a plain change on type 3
        elif choice == len(BAD_FIELDS) + 2:
            entries[i][4] = {1: 0, 2: 1}.get(entries[i][2], None)  # contradicts hot / dead
        else:
            entries[i][draw(st.sampled_from([3, 4]))] = None
    return width, height, [tuple(e) for e in entries]


def outcome(build):
    """The map `build()` returns, or the message of the DefectMapError it raises."""
    try:
        return build()
    except DefectMapError as error:
        return f"error: {error}"


def as_plain_tuples(dm):
    return [(d.x, d.y, d.type, d.channel, d.state) for d in dm.defects]


@settings(max_examples=200, deadline=None)
@given(raw_entry_lists())
def test_property_whole_list_check_equals_per_entry_check_on_valid_maps(case):
    width, height, entries, normal = case
    columns = list(zip(*entries)) if entries else [()] * 5
    fast = DefectMap.from_columns(width, height, *columns)
    built = DefectMap(width, height, [Defect(*e) for e in entries])
    records = DefectMap.from_records(width, height, entries)
    with per_entry_only():
        slow = DefectMap(width, height, [Defect(*e) for e in entries])
    assert as_plain_tuples(fast) == normal  # the hand-written normal form
    assert fast == built == records == slow
    for dm in (fast, built, records):
        assert all(type(v) is int or v is None for d in dm.defects for v in vars(d).values())
        mask, values = loop_arrays(dm)
        np.testing.assert_array_equal(dm.fixed_mask, mask)
        np.testing.assert_array_equal(dm.fixed_values, values)


@settings(max_examples=300, deadline=None)
@given(maybe_bad_entry_lists())
def test_property_whole_list_check_names_the_same_bad_entry(case):
    width, height, entries = case
    columns = list(zip(*entries)) if entries else [()] * 5
    fast = outcome(lambda: DefectMap.from_columns(width, height, *columns))
    built = outcome(lambda: DefectMap(width, height, [Defect(*e) for e in entries]))
    with per_entry_only():
        slow = outcome(lambda: DefectMap(width, height, [Defect(*e) for e in entries]))
    assert fast == built == slow


MUTATIONS = [(name, bad(5, 4)) for name, bad in BAD_FIELDS] + [
    ("channel", 0), ("channel", None), ("state", None), ("state", 0), ("state", 1),
]
"""Bad values, and values bad on some types only (a channel on a hot pixel, no state on type 3)."""
BASE_ENTRIES = [(1, 1, 1, None, None), (2, 1, 2, None, 0), (3, 2, 3, "g", 1), (0, 0, 3, 2, 0),
                (4, 3, 3, " R", 1)]


@pytest.mark.parametrize("index", range(len(BASE_ENTRIES)))
@pytest.mark.parametrize(("name", "value"), MUTATIONS)
def test_every_bad_field_on_every_type_gets_the_per_entry_message(name, value, index):
    entries = [list(e) for e in BASE_ENTRIES]
    entries[index][("x", "y", "type", "channel", "state").index(name)] = value
    columns = list(zip(*entries))
    fast = outcome(lambda: DefectMap.from_columns(5, 4, *columns))
    with per_entry_only():
        slow = outcome(lambda: DefectMap.from_columns(5, 4, *columns))
    assert fast == slow
    text = json_text(5, 4, entries)
    fast = outcome(lambda: DefectMap.from_bytes(text, "json"))
    with per_entry_only():
        assert outcome(lambda: DefectMap.from_bytes(text, "json")) == fast


def json_text(width, height, entries):
    """A JSON map of raw entries (type 1 and 2 entries without channel / state keys at times)."""
    def entry(e):
        out = {"x": e[0], "y": e[1], "type": e[2]}
        if e[3] is not None or e[2] == 3:
            out["channel"] = e[3]
        if e[4] is not None or e[2] == 3:
            out["state"] = e[4]
        return out
    plain = [tuple(v.item() if isinstance(v, np.generic) else v for v in e) for e in entries]
    return json.dumps({"width": width, "height": height, "defects": [entry(e) for e in plain]})


def csv_text(width, height, entries, spaces):
    lines = [f"# width={width}", "x, y, type, channel, state", f"#height = {height}", ""]
    for e in entries:
        fields = ["" if v is None else str(v) for v in e]
        lines.append(spaces.join(fields))
    return "\n".join(lines) + "\n"


@settings(max_examples=200, deadline=None)
@given(st.one_of(maybe_bad_entry_lists(), raw_entry_lists().map(lambda c: c[:3])),
       st.sampled_from([",", " , ", ",\t"]))
def test_property_json_and_csv_readers_equal_their_per_line_reading(case, separator):
    width, height, entries = case
    plain = [tuple(v.item() if isinstance(v, np.generic) else v for v in e) for e in entries]
    for fmt, text in (("json", json_text(width, height, plain)),
                      ("csv", csv_text(width, height, plain, separator))):
        fast = outcome(lambda: DefectMap.from_bytes(text.encode(), fmt))
        with per_entry_only():
            slow = outcome(lambda: DefectMap.from_bytes(text.encode(), fmt))
        assert fast == slow, (fmt, text)


def test_csv_and_json_fall_back_for_forms_only_the_per_line_reader_takes():
    csv = '# width=4\n# height=3\nx,y,type,channel,state\n"1",2,3,"g",1\n0,0,1,,\n'
    assert DefectMap.from_bytes(csv, "csv") == DefectMap(4, 3, [Defect.stuck(1, 2, 1, 1),
                                                               Defect.hot(0, 0)])
    data = {"width": 4, "height": 3, "defects": [{"x": 1, "y": 2, "type": 2}, [0, 0, 1]]}
    with pytest.raises(DefectMapError, match="defect #1: expected an object, got list"):
        DefectMap.from_json_dict(data)
    data["defects"][1] = {"x": 0, "y": 0, "type": 3, "channel": "r"}
    with pytest.raises(DefectMapError, match="defect #1: missing key 'state' of a type 3 defect"):
        DefectMap.from_json_dict(data)


def loop_from_arrays(mask, values):
    """Independent reference of DefectMap.from_arrays: one pixel at a time, in raster order."""
    entries = []
    height, width = mask.shape[:2]
    for y in range(height):
        for x in range(width):
            fixed = [c for c in range(3) if mask[y, x, c]]
            stuck_at = [int(values[y, x, c]) for c in fixed]
            if len(fixed) == 3 and stuck_at in ([1, 1, 1], [0, 0, 0]):
                entries.append((x, y, 1 if stuck_at[0] == 1 else 2, None, None))
            else:
                entries.extend((x, y, 3, c, s) for c, s in zip(fixed, stuck_at))
    return entries


@settings(max_examples=150, deadline=None)
@given(st.integers(1, 20), st.integers(1, 20), st.data())
def test_property_from_arrays_and_png_equal_a_per_pixel_loop(width, height, data):
    # A mostly-good panel with whole-pixel and single sub-pixel faults, of mixed values.
    codes = data.draw(st.lists(st.sampled_from([128] * 6 + [0, 255]), min_size=height * width * 3,
                               max_size=height * width * 3))
    image = np.array(codes, dtype=np.uint8).reshape(height, width, 3)
    for y, x in data.draw(st.lists(st.tuples(st.integers(0, height - 1), st.integers(0, width - 1)),
                                   max_size=4)):
        image[y, x] = data.draw(st.sampled_from([0, 255]))  # a hot or dead pixel
    mask, values = image != 128, (image == 255).astype(data.draw(st.sampled_from([np.float32, bool,
                                                                                 np.uint8])))
    dm = DefectMap.from_arrays(mask, values)
    assert as_plain_tuples(dm) == loop_from_arrays(mask, values)
    png = iio.imwrite("<bytes>", image, plugin="pillow", extension=".png")
    assert DefectMap.from_bytes(png, "png") == dm
    np.testing.assert_array_equal(dm.fixed_mask, mask)
    np.testing.assert_array_equal(dm.fixed_values, values.astype(np.float32))


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 12), st.integers(1, 12), st.data())
def test_property_from_arrays_names_the_first_bad_value_in_raster_order(width, height, data):
    mask = np.array(data.draw(st.lists(st.booleans(), min_size=height * width * 3,
                                       max_size=height * width * 3))).reshape(height, width, 3)
    values = np.zeros((height, width, 3))
    bad = data.draw(st.lists(st.tuples(st.integers(0, height - 1), st.integers(0, width - 1),
                                       st.integers(0, 2), st.sampled_from([0.5, -1.0, 2.0])),
                             min_size=1, max_size=3))
    for y, x, c, v in bad:
        values[y, x, c] = v
    wrong = mask & (values != 0) & (values != 1)
    if not wrong.any():
        DefectMap.from_arrays(mask, values)
        return
    y, x, c = np.argwhere(wrong)[0]
    message = (f"fixed value {float(values[y, x, c])!r} at x={x}, y={y}, channel {'rgb'[c]} is neither "
               "0 (stuck off) nor 1 (stuck on)")
    with pytest.raises(DefectMapError) as raised:
        DefectMap.from_arrays(mask, values)
    assert str(raised.value) == message


@pytest.mark.parametrize("fmt, text, message", [
    ("csv", "# width=160\n# height=90\nx,y,type,channel,state\n" + "1" * 5000 + ",2,1,,\n",
     "line 4: x='" + "1" * 40 + "...' is not an integer of at most 4,000 digits"),
    ("csv", "# width=" + "1" * 5000 + "\n# height=90\nx,y,type,channel,state\n1,2,1,,\n",
     "line 1: width='" + "1" * 40 + "...' is not an integer of at most 4,000 digits"),
    ("json", '{"width": ' + "1" * 5000 + ', "height": 90, "defects": []}',
     "malformed JSON: Exceeds the limit"),
])
def test_numbers_too_long_for_int_conversion_are_a_defect_map_error(fmt, text, message):
    # Python refuses int() of more than 4,300 digits with a bare ValueError; a service
    # receiving such a file must answer with the map's own error, not a 500.
    with pytest.raises(DefectMapError) as caught:
        DefectMap.from_bytes(text.encode(), fmt)
    assert message in str(caught.value)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(width=st.integers(1, 40), height=st.integers(1, 30), multiplier=st.sampled_from([0, 500, 5000, 50000]),
       seed=st.integers(0, 2 ** 16), clusters=st.integers(0, 3))
def test_fixed_subpixels_are_the_masks_nonzero_places_and_values(width, height, multiplier, seed, clusters):
    """The oracle: np.nonzero of the panel-sized mask (raster order) and fixed_values there."""
    from hypothesis import assume

    try:
        defect_map = DefectMap.simulate(width, height, density_multiplier=multiplier, seed=seed, clusters=clusters)
    except DefectMapError:  # more defects or clusters than the panel holds
        assume(False)
    rows, cols, chans, values = defect_map.fixed_subpixels()
    want = np.nonzero(defect_map.fixed_mask)
    for got, expected in zip((rows, cols, chans), want):
        np.testing.assert_array_equal(got, expected)
    assert values.dtype == np.float32
    np.testing.assert_array_equal(values, defect_map.fixed_values[want])
    assert not any(array.flags.writeable for array in (rows, cols, chans, values))


def test_fixed_subpixels_of_mixed_types_and_after_pickling():
    import pickle

    defect_map = DefectMap(5, 4, [Defect.stuck(4, 3, "b", 1), Defect.dead(0, 0), Defect.hot(2, 1),
                                  Defect.stuck(3, 1, "r", 0)])
    rows, cols, chans, values = defect_map.fixed_subpixels()
    assert list(zip(rows.tolist(), cols.tolist(), chans.tolist(), values.tolist())) == [
        (0, 0, 0, 0.0), (0, 0, 1, 0.0), (0, 0, 2, 0.0), (1, 2, 0, 1.0), (1, 2, 1, 1.0), (1, 2, 2, 1.0),
        (1, 3, 0, 0.0), (3, 4, 2, 1.0)]
    again = pickle.loads(pickle.dumps(defect_map))
    assert "_subpixel_cache" not in again.__dict__  # a cache, rebuilt rather than shipped
    for got, want in zip(again.fixed_subpixels(), (rows, cols, chans, values)):
        np.testing.assert_array_equal(got, want)
