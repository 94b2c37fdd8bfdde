"""The dashboard in headless Chromium: the yield it shows is the API's; login, lot view; screenshots.

The second test drives Chromium over the DevTools protocol like a yield engineer: reads are
private, so it logs in on the form, opens a lot whose panels share a dead driver column and a
reticle stitching seam, checks that the heat maps show both as the browser decoded them and that
the histogram is drawn (and that the browser logged no CSP violation),
saves ``benchmarks/results/service_lot.png`` (with DEFECTFIX_RECORD_RESULTS=1) and logs out.
"""

from html.parser import HTMLParser

import numpy as np
import pytest

from defectfix.defects import Defect, DefectMap
from service_helpers import READ_KEY, RESULTS, WRITE, Browser, chromium, register, require_chromium, \
    running_service, small_map, wait_job

pytestmark = pytest.mark.timeout(300)


class _Cells(HTMLParser):
    """Text of every ``<td data-field=...>`` per ``<tr data-lot=...>``, and elements by id."""

    def __init__(self):
        super().__init__()
        self.rows, self.ids, self._lot, self._field, self._id = {}, {}, None, None, None

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "tr" and "data-lot" in attrs:
            self._lot = attrs["data-lot"]
            self.rows[self._lot] = {}
        if tag == "td" and "data-field" in attrs and self._lot:
            self._field = attrs["data-field"]
            self.rows[self._lot][self._field] = ""
        if "id" in attrs:
            self._id = attrs["id"]
            self.ids.setdefault(self._id, "")

    def handle_endtag(self, tag):
        if tag == "td":
            self._field = None
        if tag == "tr":
            self._lot = None

    def handle_data(self, data):
        if self._field:
            self.rows[self._lot][self._field] += data
        if self._id and data.strip():
            self.ids[self._id] += data.strip()
            self._id = None


def _cells(html: str) -> _Cells:
    parser = _Cells()
    parser.feed(html)
    return parser


def _percent(value):
    return "\u2013" if value is None else f"{100 * value:.1f}\u00a0%"


def test_dashboard_shows_the_api_yield_and_the_panel_images(tmp_path):
    binary = require_chromium()
    with running_service(tmp_path / "svc") as server, server.client() as client:
        maps = {("LOT-NORTH", "N-CLEAN"): DefectMap(160, 90), ("LOT-NORTH", "N-PASS"): small_map(10, seed=41),
                ("LOT-NORTH", "N-FAIL"): small_map(100, seed=42), ("LOT-NORTH", "N-WAIT"): small_map(10, seed=43),
                ("LOT-SOUTH", "S-PASS"): small_map(10, seed=44), ("LOT-SOUTH", "S-CLEAN"): DefectMap(160, 90)}
        panels = {serial: register(client, serial, lot, m).json() for (lot, serial), m in maps.items()}
        for serial in ("N-PASS", "N-FAIL", "S-PASS"):
            job = client.post(f"/v1/panels/{panels[serial]['id']}/corrections", headers=WRITE).json()
            wait_job(client, job["id"])
        lots = {lot["lot"]: lot for lot in client.get("/v1/lots").json()["data"]}
        assert (lots["LOT-NORTH"]["corrected_pass"], lots["LOT-NORTH"]["pending"]) == (2, 1)

        page = _cells(chromium(binary, tmp_path / "profile", f"{server.url}/dashboard", "--dump-dom"))
        assert set(page.rows) == set(lots)
        for name, lot in lots.items():
            shown = page.rows[name]
            for field in ("panels", "iso_pass", "corrected_pass", "pending"):
                assert int(shown[field]) == lot[field], (name, field)
            for field in ("iso_yield", "corrected_yield"):
                assert shown[field].strip().startswith(_percent(lot[field])), (name, field, shown[field])

        lot_page = _cells(chromium(binary, tmp_path / "profile", f"{server.url}/dashboard/lots/LOT-NORTH",
                                   "--dump-dom"))
        assert int(lot_page.rows["LOT-NORTH"]["panels"]) == lots["LOT-NORTH"]["panels"]

        record = client.get(f"/v1/panels/{panels['N-FAIL']['id']}").json()
        panel_url = f"{server.url}/dashboard/panels/{record['id']}"
        panel_page = _cells(chromium(binary, tmp_path / "profile", panel_url, "--dump-dom"))
        assert panel_page.ids["iso-class"] == record["iso_class"]
        assert panel_page.ids["after"] == "fail"

        RESULTS.mkdir(parents=True, exist_ok=True)
        shots = {"service_dashboard.png": f"{server.url}/dashboard", "service_dashboard_panel.png": panel_url}
        for name, url in shots.items():
            chromium(binary, tmp_path / "profile", url, f"--screenshot={RESULTS / name}", "--window-size=1280,900",
                     "--virtual-time-budget=5000")
    import imageio.v3 as iio

    for name in shots:
        image = iio.imread(RESULTS / name)
        assert image.shape[:2] == (900, 1280) and np.ptp(image) > 100  # a page, not a blank


def test_browser_logs_in_opens_a_lot_with_its_heat_map_and_logs_out(tmp_path):
    binary = require_chromium()
    lot = "LOT-COLUMN"
    with running_service(tmp_path / "svc", env={"DEFECTFIX_PUBLIC_READ": "false"}) as server, \
            server.client(headers={"X-API-Key": READ_KEY}) as client:
        ids = []
        rng = np.random.default_rng(7)
        for i in range(8):
            # a dead driver column at x=120 on every panel, a reticle stitching seam at row 45 (stuck
            # sub-pixels at a third of its columns), random defects around both
            spread = [d for d in small_map(10, seed=700 + i).defects if d.x != 120 and d.y != 45]
            seam = [Defect.stuck(int(x), 45, "g", 1) for x in rng.choice(160, 53, replace=False) if x != 120]
            defects = DefectMap(160, 90, [*spread, *seam, *(Defect.dead(120, y) for y in range(90))])
            ids.append(register(client, f"COL-{i}", lot, defects).json()["id"])
        for panel_id in ids[:3]:
            job = client.post(f"/v1/panels/{panel_id}/corrections", headers=WRITE).json()
            assert wait_job(client, job["id"], timeout=180)["status"] == "succeeded"
        expected = client.get(f"/v1/lots/{lot}").json()

        with Browser(binary, tmp_path / "cdp-profile") as browser:
            browser.open(f"{server.url}/dashboard")
            assert browser.evaluate("location.pathname") == "/dashboard/login"
            browser.act(f"document.getElementById('api_key').value = {READ_KEY!r};"
                        "document.querySelector('form.login').submit()")
            assert browser.evaluate("location.pathname") == "/dashboard"
            assert browser.evaluate("document.cookie") == ""  # HttpOnly: no script can read the session
            assert browser.evaluate("document.getElementById('signed-in').textContent") == "signed in (read)"
            browser.act(f"document.querySelector('a[href=\"/dashboard/lots/{lot}\"]').click()")
            assert browser.evaluate("location.pathname") == f"/dashboard/lots/{lot}"
            shown = browser.evaluate("Object.fromEntries([...document.querySelectorAll('#lot td[data-field]')]"
                                     ".map(td => [td.dataset.field, td.textContent.trim()]))")
            for field in ("panels", "iso_pass", "corrected_pass", "pending"):
                assert int(shown[field]) == expected[field], field
            images = browser.evaluate("[...document.querySelectorAll('#heatmaps img')].map(i => "
                                      "({id: i.id, ok: i.complete && i.naturalWidth > 0, w: i.naturalWidth}))")
            assert [i["id"] for i in images] == ["heatmap-hot", "heatmap-dead", "heatmap-stuck"]
            assert all(i["ok"] for i in images), images
            # as the browser decoded the heat maps: the dead column is the brightest column of the
            # dead-pixel map, the seam the brightest row of the stuck-sub-pixel map
            brightest = """((id, columns) => {
                const img = document.getElementById(id);
                const canvas = document.createElement('canvas');
                canvas.width = img.naturalWidth; canvas.height = img.naturalHeight;
                const ctx = canvas.getContext('2d'); ctx.drawImage(img, 0, 0);
                const data = ctx.getImageData(0, 0, canvas.width, canvas.height).data;
                const sums = new Array(columns ? canvas.width : canvas.height).fill(0);
                for (let y = 0; y < canvas.height; y++)
                  for (let x = 0; x < canvas.width; x++) sums[columns ? x : y] += data[4 * (y * canvas.width + x)];
                return sums.indexOf(Math.max(...sums)) / sums.length;
            })"""
            column = browser.evaluate(f"{brightest}('heatmap-dead', true)")
            assert abs(column - 120 / 160) < 1 / 80 + 1e-9, column
            row = browser.evaluate(f"{brightest}('heatmap-stuck', false)")
            assert abs(row - 45 / 90) < 1 / 45 + 1e-9, row
            bars = browser.evaluate("document.querySelectorAll('#psnr-histogram rect.after').length")
            assert bars >= 1
            violations = [t for t in browser.console() if "Content Security Policy" in t or "Refused to" in t]
            assert not violations, violations
            RESULTS.mkdir(parents=True, exist_ok=True)
            browser.screenshot(RESULTS / "service_lot.png")
            browser.act("document.getElementById('logout').click()")
            assert browser.evaluate("location.pathname") == "/dashboard/login"
            browser.open(f"{server.url}/dashboard/lots/{lot}")
            assert browser.evaluate("location.pathname") == "/dashboard/login"  # the session is gone
    import imageio.v3 as iio

    shot = iio.imread(RESULTS / "service_lot.png")
    assert shot.shape[1] == 1280 and shot.shape[0] > 900 and np.ptp(shot) > 100
    print(f"\nlot view screenshot: {RESULTS / 'service_lot.png'}")
