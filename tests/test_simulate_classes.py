"""``DefectMap.simulate``: a simulated class with clusters classifies as that class, and a density
of at most 1x class IV stays within class IV.

Oracles: the ISO 13406-2 limits written out here by hand (Table S.1 of the seed plus the
standard's cluster columns, per million pixels), a brute-force cluster count (every pair of
defects compared, from test_defects), and the classification rule "every count <= limit x W H / 1e6".
"""

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from defectfix.defects import DefectMap
from defectfix.errors import DefectMapError

from test_defects import brute_force_clusters

LIMITS = {  # type 1, type 2, type 3, clusters of type 1/2, clusters of type 3
    "I": (0, 0, 0, 0, 0),
    "II": (2, 2, 5, 0, 2),
    "III": (5, 15, 50, 0, 5),
    "IV": (50, 150, 500, 5, 50),
}


def most_clusters(iso_class, pixels):
    """Pairs of one type the class allows: two defects each, within the type and cluster limits."""
    t1, t2, t3, c12, c3 = (math.floor(v * pixels / 1e6) for v in LIMITS[iso_class])
    return min(c12, t1 // 2 + t2 // 2) + min(c3, t3 // 2)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(width=st.integers(60, 400), height=st.integers(60, 300), iso_class=st.sampled_from(list(LIMITS)),
       share=st.floats(0, 1), seed=st.integers(0, 2 ** 16))
def test_a_class_with_clusters_classifies_as_that_class(width, height, iso_class, share, seed):
    pixels = width * height
    clusters = round(share * most_clusters(iso_class, pixels))
    dm = DefectMap.simulate(width, height, iso_class=iso_class, seed=seed, clusters=clusters)
    result = dm.classify()
    most = [math.floor(v * pixels / 1e6) for v in LIMITS[iso_class][:3]]
    assert [result.counts[k] for k in ("type1", "type2", "type3")] == most  # the class's most, pairs included
    whole = [(d.x, d.y) for d in dm.defects if d.type != 3]
    stuck = [(d.x, d.y) for d in dm.defects if d.type == 3]
    assert brute_force_clusters(whole) + brute_force_clusters(stuck) == clusters
    for limit, key in zip(LIMITS[iso_class], ("type1", "type2", "type3", "clusters_type12", "clusters_type3")):
        assert result.counts[key] <= limit * pixels / 1e6, key
    assert result.iso_class == (iso_class if any(most) else "I")


@pytest.mark.parametrize("iso_class", list(LIMITS))
def test_one_cluster_more_than_the_class_allows_is_refused(iso_class):
    most = most_clusters(iso_class, 1280 * 720)
    with pytest.raises(DefectMapError, match=f"class {iso_class} allows at most {most} cluster"):
        DefectMap.simulate(1280, 720, iso_class=iso_class, clusters=most + 1)


def test_the_prototype_panels_cluster_allowances():
    # by hand, at 0.9216 million pixels: II 1 type 3 cluster (floor 1.84), IV 4 + 46
    assert [most_clusters(c, 1280 * 720) for c in LIMITS] == [0, 1, 4, 50]


@pytest.mark.parametrize("multiplier", [1, 0.5, 0.9999])
def test_a_density_up_to_class_iv_keeps_class_iv_counts(multiplier):
    pixels = 1280 * 720
    counts = DefectMap.simulate(1280, 720, density_multiplier=multiplier, seed=0).counts()
    for limit, key in zip(LIMITS["IV"], ("type1", "type2", "type3")):
        assert counts[key] <= limit * pixels / 1e6
        # the nearest count the class IV limit allows
        assert counts[key] == min(round(limit * multiplier * pixels / 1e6), math.floor(limit * pixels / 1e6))


def test_1x_class_iv_is_class_iv_for_most_seeds():
    # uniform positions cluster by chance; the seeds 0-19 all stay within class IV's cluster limits
    classes = {DefectMap.simulate(1280, 720, density_multiplier=1, seed=s).classify().iso_class for s in range(20)}
    assert classes == {"IV"}


def test_above_1x_the_counts_round_to_the_nearest():
    # 10x on the prototype panel: 460.8 -> 461, 1382.4 -> 1382, 4608 (Figure S.13's map unchanged)
    assert DefectMap.simulate(1280, 720, density_multiplier=10, seed=0).counts() == {
        "type1": 461, "type2": 1382, "type3": 4608}
