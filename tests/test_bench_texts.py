"""The benchmarks' written conclusions say what their numbers say.

Oracles: hand-made result rows whose verdicts are worked out by hand below.
"""

import pytest

from defectfix.bench import accuracy, headroom


def _headroom_rows(gains):
    """Rows of one density: the mean gain (dB) per headroom (percent), two images alike."""
    return [{"density": "10x class IV", "headroom_percent": h, "gain_db": g, "at_full_percent": 0.5,
             "at_zero_percent": 1.0} for h, g in gains.items() for _ in range(2)]


def test_headroom_that_does_not_pay_names_the_headroom_of_the_largest_gain_with_its_gain():
    # H = 5 gains most (+0.10 over H = 0), below the 0.25 dB that pays; H = 2 is within 0.05 of it
    (line,) = headroom._recommendation(_headroom_rows({0: 8.00, 2: 8.06, 5: 8.10, 10: 7.90}))
    assert "no headroom adds 0.25 dB or more (the most: +0.10 dB, at H = 5 %): keep H = 0" in line, line
    assert "beyond H = 5 % the gain falls (-0.10 dB at 10 %)" in line, line


def test_headroom_that_pays_is_the_smallest_within_0p05_db_of_the_best():
    (line,) = headroom._recommendation(_headroom_rows({0: 8.00, 2: 8.40, 5: 8.43, 10: 8.20}))
    assert "H = 2 % adds +0.40 dB for 2 % of peak brightness" in line, line
    assert "beyond H = 2 % the gain falls (+0.20 dB at 10 %)" in line, line


def _row(solver, psnr, ref, ceiling=60.0):
    return {"solver": solver, "psnr_panel_db": psnr, "psnr_gap_db": ref - psnr,
            "psnr_gap_capped_db": min(ref, ceiling) - min(psnr, ceiling)}


def test_a_gap_the_ceiling_hides_is_shown_uncapped():
    # 97.7 dB reference, solvers at 61.5 and 62.7: both above the 60 dB cap, capped gap 0
    cell = accuracy._gap_cell([_row("pg", 61.5, 97.7), _row("pg", 62.7, 97.7)], 60.0)
    assert cell.startswith("+0.000 / +0.000 (uncapped +35.6: above 60 dB"), cell


def test_a_gap_below_the_ceiling_is_left_as_it_is():
    cell = accuracy._gap_cell([_row("sart", 45.0, 45.2), _row("sart", 44.0, 44.5)], 60.0)
    assert cell == "+0.350 / +0.500", cell


def test_quick_accuracy_names_its_panel_once():
    from defectfix.pupils import projection_for

    config = accuracy.AccuracyConfig.quick()
    geometry = accuracy._geometry(config)
    text = accuracy._markdown([], accuracy.AccuracyConfig(panel=config.panel, densities=()), [], geometry,
                              projection_for(geometry), {}, 60.0)
    first = text.splitlines()[2]
    assert "prototype optics (320 x 180 panel)" in first and first.count("320 x 180") == 1, first
    header = next(line for line in text.splitlines() if line.startswith("| density"))
    assert "capped at 60" in header


@pytest.mark.parametrize("panel, expected", [(None, "prototype"), ((320, 180), "prototype optics")])
def test_bench_geometry(panel, expected):
    geometry = accuracy._geometry(accuracy.AccuracyConfig(panel=panel))
    assert geometry.name == expected
    assert (geometry.display_width_px, geometry.display_height_px) == (panel or (1280, 720))
