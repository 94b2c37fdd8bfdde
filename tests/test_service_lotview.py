"""Issue 14, defect 6 and the lot view: browser login with reads private, and a lot's figures.

A real ``defectfix serve`` with ``public_read`` off (``--no-public-read``), on SQLite and on
PostgreSQL. The login form exchanges a key for a signed HttpOnly SameSite cookie that then reads
pages, the API and the pages' own images, never writes; logout ends it. The lot report's heat
maps are checked against an independent count (``numpy.histogram2d`` of the maps this test
registered), with a dead driver column repeated on every panel standing out; the yield by class,
PSNR histogram and CSV export against the records the API returns.
"""

import csv
import io
import math
import re

import numpy as np
import pytest

from defectfix.defects import Defect, DefectMap
from service_helpers import READ_KEY, WRITE, WRITE_KEY, register, running_service_on, small_map, \
    wait_job

pytestmark = pytest.mark.timeout(300)

READ = {"X-API-Key": READ_KEY}
LOT = "LOT-SEAM"
DEAD_COLUMN = 37
TYPES = {"hot": 1, "dead": 2, "stuck": 3}


def _with_dead_column(defects: DefectMap) -> DefectMap:
    """The map plus a dead driver column at x=37 (every row), replacing what was there."""
    kept = [d for d in defects.defects if d.x != DEAD_COLUMN]
    return DefectMap(160, 90, [*kept, *(Defect.dead(DEAD_COLUMN, y) for y in range(90))])


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def lot_server(request, tmp_path_factory):
    data_dir = tmp_path_factory.mktemp(f"lotview-{request.param}")
    env = {"DEFECTFIX_PUBLIC_READ": "false"}

    def seeded(srv):
        maps = {f"SEAM-{i}": _with_dead_column(small_map(10, seed=500 + i)) for i in range(6)}
        maps["SEAM-CLEAN"] = DefectMap(160, 90)
        with srv.client(headers=READ) as client:
            ids = {serial: register(client, serial, LOT, m).json()["id"] for serial, m in maps.items()}
            register(client, "OTHER-1", "LOT-OTHER", small_map(1, seed=7))
            jobs = [client.post(f"/v1/panels/{ids[s]}/corrections", headers=WRITE).json()["id"]
                    for s in ("SEAM-0", "SEAM-1", "SEAM-CLEAN")]
            finished = [wait_job(client, job, timeout=180) for job in jobs]
        assert all(j["status"] == "succeeded" for j in finished), finished
        return srv, maps, ids, finished

    with running_service_on(request.param, data_dir, env=env) as srv:
        yield seeded(srv)


def _login(client, key=READ_KEY, headers=None):
    return client.post("/dashboard/login", data={"api_key": key, "next": f"/dashboard/lots/{LOT}"},
                       headers=headers)


def test_6_login_exchanges_a_key_for_a_session_cookie_that_reads_and_never_writes(lot_server):
    srv, _, ids, finished = lot_server
    with srv.client() as browser:
        away = browser.get(f"/dashboard/lots/{LOT}")
        assert away.status_code == 303 and away.headers["location"] == f"/dashboard/login?next=/dashboard/lots/{LOT}"
        assert browser.get("/v1/lots").status_code == 401
        form = browser.get("/dashboard/login")
        assert form.status_code == 200 and 'type="password"' in form.text and 'name="api_key"' in form.text

        wrong = _login(browser, "not-a-key")
        assert wrong.status_code == 401 and "not a configured API key" in wrong.text and not browser.cookies
        assert _login(browser, headers={"Origin": "http://evil.example"}).status_code == 403

        answer = _login(browser)
        assert answer.status_code == 303 and answer.headers["location"] == f"/dashboard/lots/{LOT}"
        cookie = answer.headers["set-cookie"]
        for flag in ("HttpOnly", "SameSite=strict", "Path=/", "Max-Age=28800"):
            assert flag.lower() in cookie.lower(), cookie
        assert READ_KEY not in cookie  # the key itself never leaves the server

        page = browser.get(f"/dashboard/lots/{LOT}")
        assert page.status_code == 200 and 'id="logout"' in page.text and "signed in (read)" in page.text
        assert browser.get(f"/v1/lots/{LOT}").json()["panels"] == 7  # the API reads with the cookie
        artifact = browser.get(finished[0]["artifacts"]["retina_corrected.png"])  # a page's own image
        assert artifact.status_code == 200 and artifact.headers["content-type"] == "image/png"
        assert browser.get(f"/v1/panels/{ids['SEAM-0']}/defect-map", params={"format": "png"}).status_code == 200
        write = browser.post(f"/v1/panels/{ids['SEAM-2']}/corrections")
        assert write.status_code == 401  # a cookie never writes: a cross-site form cannot act for the browser

        value = browser.cookies["defectfix_session"]
        role, expires, key_id, signature = value.split(".")
        for forged in (f"write.{expires}.{key_id}.{signature}", f"read.{int(expires) + 10**6}.{key_id}.{signature}",
                       f"{value[:-1]}{'0' if value[-1] != '0' else '1'}"):
            with srv.client(cookies={"defectfix_session": forged}) as other:
                assert other.get("/v1/lots").status_code == 401
                assert other.get("/dashboard").status_code == 303

        out = browser.post("/dashboard/logout")
        assert out.status_code == 303 and out.headers["location"] == "/dashboard/login"
        assert "max-age=0" in out.headers["set-cookie"].lower()
        assert not browser.cookies
        assert browser.get("/dashboard").status_code == 303
    with srv.client() as browser:  # a write key logs in too, and its session still only reads
        assert _login(browser, WRITE_KEY).status_code == 303
        assert browser.get("/dashboard").status_code == 200
        assert browser.post(f"/v1/panels/{ids['SEAM-2']}/corrections").status_code == 401


def _oracle_heatmaps(maps, bins_x, bins_y):
    counts = {name: np.zeros((bins_y, bins_x), int) for name in TYPES}
    for defects in maps:
        for name, code in TYPES.items():
            chosen = [d for d in defects.defects if d.type == code]
            if chosen:
                x = np.array([d.x for d in chosen]) + 0.5  # pixel centres: never on a bin edge
                y = np.array([d.y for d in chosen]) + 0.5
                counts[name] += np.histogram2d(y, x, bins=[bins_y, bins_x],
                                               range=[[0, defects.height], [0, defects.width]])[0].astype(int)
    return counts


def test_lot_report_heat_maps_equal_an_independent_count_and_show_the_dead_column(lot_server):
    srv, maps, _, _ = lot_server
    with srv.client(headers=READ) as client:
        report = client.get(f"/v1/lots/{LOT}/report").json()
        fine = client.get(f"/v1/lots/{LOT}/report", params={"bins_x": 160, "bins_y": 90}).json()
    heatmap = report["heatmap"]
    assert (heatmap["bins_x"], heatmap["bins_y"], heatmap["panels"]) == (80, 45, 7)
    expected = _oracle_heatmaps(maps.values(), 80, 45)
    for name in TYPES:
        np.testing.assert_array_equal(np.array(heatmap["counts"][name]), expected[name], err_msg=name)
    dead = np.array(heatmap["counts"]["dead"])
    column = DEAD_COLUMN * 80 // 160
    assert dead.sum(axis=0).argmax() == column and dead[:, column].sum() >= 6 * 90
    per_pixel = np.array(fine["heatmap"]["counts"]["dead"])  # one bin per pixel: the column is exact
    assert (per_pixel[:, DEAD_COLUMN] == 6).all()


def test_lot_report_yield_by_class_and_psnr_histogram_match_the_records(lot_server):
    srv, maps, ids, finished = lot_server
    with srv.client(headers=READ) as client:
        report = client.get(f"/v1/lots/{LOT}/report").json()
        lot = client.get(f"/v1/lots/{LOT}").json()
        panels = client.get("/v1/panels", params={"lot": LOT, "limit": 500}).json()["data"]
    by_class = {row["iso_class"]: row for row in report["by_class"] if row["panels"]}
    assert {k: v["panels"] for k, v in by_class.items()} == lot["by_class"]
    for field in ("panels", "iso_pass", "corrected_pass", "corrected_fail", "pending"):
        assert sum(row[field] for row in by_class.values()) == lot[field], field
    for name, row in by_class.items():
        mine = [p for p in panels if p["iso_class"] == name]
        assert row["corrected_pass"] == sum(p["passes_after_correction"] is True for p in mine)
        assert row["pending"] == sum(p["passes_after_correction"] is None for p in mine)
        assert row["corrected_yield"] == pytest.approx(row["corrected_pass"] / row["panels"])

    psnr = report["psnr"]
    edges = np.array(psnr["edges_db"])
    assert psnr["panels"] == len(finished) and psnr["thresholds_db"] == [40.0]
    for series, key, exact in (("before", "uncorrected_psnr_db", "exact_before"), ("after", "psnr_db", "exact_after")):
        worst = []
        for job in finished:
            reference = job["policy"]["rule"]["reference"]
            values = [math.inf if c[key][reference] is None else c[key][reference] for c in job["result"]["cases"]]
            worst.append(min(values))
        finite = [w for w in worst if math.isfinite(w)]
        np.testing.assert_array_equal(psnr[series], np.histogram(finite, bins=edges)[0])
        assert psnr[exact] == len(worst) - len(finite)


def test_lot_csv_export_has_one_row_per_panel_matching_the_maps(lot_server):
    srv, maps, ids, finished = lot_server
    with srv.client(headers=READ) as client:
        answer = client.get(f"/v1/lots/{LOT}/panels.csv")
        records = {p["serial"]: p for p in client.get("/v1/panels", params={"lot": LOT}).json()["data"]}
    assert answer.headers["content-type"].startswith("text/csv")
    assert f'filename="lot-{LOT}.csv"' in answer.headers["content-disposition"]
    rows = list(csv.DictReader(io.StringIO(answer.text)))
    assert sorted(r["serial"] for r in rows) == sorted(maps)
    decided = {job["panel_id"]: job for job in finished}
    for row in rows:
        defects, record = maps[row["serial"]], records[row["serial"]]
        counts = defects.counts()
        assert (int(row["hot_defects"]), int(row["dead_defects"]), int(row["stuck_defects"])) == \
            (counts["type1"], counts["type2"], counts["type3"])
        assert row["iso_class"] == record["iso_class"] == defects.classify().iso_class
        assert int(row["panel_id"]) == record["id"] and row["iso_pass"] == str(record["iso_pass"])
        job = decided.get(record["id"])
        if job is None:
            assert row["worst_psnr_after_db"] == "" and row["passes_after_correction"] in ("", "True")
        else:
            assert row["correction_passed"] == str(job["passed"])
            worst = job["decision"]["worst_psnr_db"]
            assert (row["worst_psnr_after_db"] == "inf") if worst is None else \
                float(row["worst_psnr_after_db"]) == pytest.approx(worst)


def test_lot_page_draws_its_figures_without_loading_anything_from_elsewhere(lot_server):
    srv, _, _, _ = lot_server
    with srv.client() as browser:
        _login(browser)
        page = browser.get(f"/dashboard/lots/{LOT}")
    html = page.text
    for name in TYPES:
        assert f'id="heatmap-{name}" src="data:image/png;base64,' in html
    assert 'id="psnr-histogram"' in html and 'id="by-class"' in html and 'id="csv-export"' in html
    assert not re.search(r'(src|href|action)="(https?:)?//', html)  # no CDN, nothing from another site
    assert "<script" not in html and "style=" not in html  # nothing the CSP would have to allow
    assert page.headers["content-security-policy"].startswith("default-src 'none'")
