"""The dashboard in headless Chromium: the yield it shows is the API's; screenshots for the docs."""

from html.parser import HTMLParser

import numpy as np
import pytest

from defectfix.defects import DefectMap
from service_helpers import RESULTS, WRITE, chromium, register, require_chromium, running_service, small_map, \
    wait_job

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
