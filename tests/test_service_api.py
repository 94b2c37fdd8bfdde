"""The REST API against a real uvicorn server on 127.0.0.1, once on a SQLite file, once on PostgreSQL."""

import io

import numpy as np
import png
import pytest

from defectfix.defects import Defect, DefectMap
from service_helpers import READ_KEY, WRITE, register, running_service_on, small_map, wait_job

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def server(request, tmp_path_factory):
    data_dir = tmp_path_factory.mktemp(f"service-{request.param}")
    with running_service_on(request.param, data_dir) as srv:
        yield srv


@pytest.fixture
def client(server):
    with server.client() as c:
        yield c


def _mask_png(image: np.ndarray) -> bytes:
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", image, extension=".png")


def test_health_ready_and_openapi(client, server):
    assert client.get("/v1/health").json()["status"] == "ok"
    ready = client.get("/v1/ready").json()
    assert ready["ready"] and set(ready["checks"]) == {"database", "migrations", "artifacts", "worker"}
    paths = client.get("/v1/openapi.json").json()["paths"]
    assert {"/v1/panels", "/v1/panels/upload", "/v1/panels/{panel_id}/corrections", "/v1/jobs/{job_id}",
            "/v1/lots/{lot}", "/v1/health", "/v1/ready"} <= set(paths)
    if server.database_url is None:
        assert (server.data_dir / "defectfix.db").exists()


def test_register_classifies_and_is_idempotent(client):
    defects = small_map(10, seed=1)
    first = register(client, "IDEM-1", "LOT-IDEM", defects)
    assert first.status_code == 201, first.text
    body = first.json()
    expected = defects.classify()
    assert body["iso_class"] == expected.iso_class
    assert body["classification"]["counts"] == expected.to_dict()["counts"]
    assert (body["revision"], body["width"], body["height"]) == (1, 160, 90)
    again = register(client, "IDEM-1", "LOT-IDEM", defects)
    assert again.status_code == 200 and again.json()["id"] == body["id"]

    other = register(client, "IDEM-1", "LOT-IDEM", small_map(10, seed=2))
    assert other.status_code == 201 and other.json()["revision"] == 2
    listed = client.get("/v1/panels", params={"serial": "IDEM-1", "latest_only": False}).json()
    assert listed["count"] == 2 and {p["revision"] for p in listed["data"]} == {1, 2}
    latest = client.get("/v1/panels", params={"serial": "IDEM-1"}).json()
    assert latest["count"] == 1 and latest["data"][0]["revision"] == 2

    conflict = register(client, "IDEM-1", "ANOTHER-LOT", defects)
    assert conflict.status_code == 409 and "ANOTHER-LOT" in conflict.json()["detail"]


def test_upload_formats_give_the_same_record(client):
    defects = DefectMap(160, 90, [Defect.hot(3, 4), Defect.dead(100, 50), Defect.stuck(20, 80, "b", 1)])
    digests = set()
    for fmt in ("json", "csv", "png"):
        files = {"defect_map": (f"map.{fmt}", defects.to_bytes(fmt))}
        answer = client.post("/v1/panels/upload", headers=WRITE, files=files,
                             data={"serial": f"UP-{fmt}", "lot": "LOT-UP", "geometry": "small"})
        assert answer.status_code == 201, answer.text
        digests.add(answer.json()["map_digest"])
    assert len(digests) == 1
    # The same map in another format for a known serial is the same record.
    again = client.post("/v1/panels/upload", headers=WRITE, files={"defect_map": ("x", defects.to_bytes("png"))},
                        data={"serial": "UP-json", "lot": "LOT-UP", "geometry": "small"})
    assert again.status_code == 200
    stored = client.get(f"/v1/panels/{again.json()['id']}/defect-map", params={"format": "csv"})
    assert DefectMap.from_bytes(stored.content, "csv") == defects


def _bad_requests():
    good = small_map(1, seed=5).to_json_dict()
    out_of_range = {**good, "defects": [*good["defects"], {"x": 160, "y": 0, "type": 1}]}
    grey = np.full((90, 160, 3), 128, np.uint8)
    not_mask = grey.copy()
    not_mask[5, 7, 1] = 77
    json_body = {"serial": "BAD-1", "lot": "LOT-BAD", "geometry": "small"}
    return {
        "malformed JSON": dict(content=b'{"serial": "BAD-1", ', headers={"content-type": "application/json"}),
        "wrong panel size": dict(json={**json_body, "geometry": "prototype", "defect_map": good}),
        "coordinate out of range": dict(json={**json_body, "defect_map": out_of_range}),
        "unknown geometry": dict(json={**json_body, "geometry": "hololens", "defect_map": good}),
        "bad serial": dict(json={**json_body, "serial": "no spaces/slashes", "defect_map": good}),
        "bad defect type": dict(json={**json_body, "defect_map": {**good, "defects": [{"x": 1, "y": 1, "type": 7}]}}),
        "image not a mask": dict(upload=("m.png", _mask_png(not_mask))),
        "mask of the wrong size": dict(upload=("m.png", _mask_png(grey[:80]))),
        "grey-scale image": dict(upload=("m.png", _mask_png(grey[:, :, 0]))),
        "not an image": dict(upload=("m.png", b"\x89PNG\r\n\x1a\n-- truncated --")),
        "malformed CSV": dict(upload=("m.csv", b"x,y,type,channel,state\n1,2,three,,\n")),
        "malformed JSON file": dict(upload=("m.json", b'{"width": 160, "height": 90, "defects": [')),
        "body too large": dict(upload=("m.csv", b"x,y,type,channel,state\n" + b"#" * (17 * 1024 * 1024))),
    }


BAD = _bad_requests()
MESSAGES = {
    "malformed JSON": "json", "wrong panel size": "1280 x 720", "coordinate out of range": "x=160",
    "unknown geometry": "hololens", "bad serial": "serial", "bad defect type": '"input":7',
    "image not a mask": "not a defect mask", "mask of the wrong size": "160 x 80",
    "grey-scale image": "grayscale", "not an image": "not a PNG", "malformed CSV": "three",
    "malformed JSON file": "malformed JSON", "body too large": "larger than the limit",
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_4xx_json_naming_the_problem_and_stores_nothing(client, case):
    request = BAD[case]
    if "upload" in request:
        answer = client.post("/v1/panels/upload", headers=WRITE, files={"defect_map": request["upload"]},
                             data={"serial": "BAD-1", "lot": "LOT-BAD", "geometry": "small"})
    else:
        answer = client.post("/v1/panels", headers={**WRITE, **request.get("headers", {})},
                             **{k: v for k, v in request.items() if k != "headers"})
    assert 400 <= answer.status_code < 500, answer.text
    assert answer.headers["content-type"].startswith("application/json")
    assert MESSAGES[case].lower() in answer.text.lower(), answer.text
    assert client.get("/v1/panels", params={"serial": "BAD-1", "latest_only": False}).json()["count"] == 0


def test_access_needs_keys_for_writes(client):
    body = {"serial": "AUTH-1", "lot": "LOT-AUTH", "geometry": "small",
            "defect_map": DefectMap(160, 90).to_json_dict()}
    assert client.post("/v1/panels", json=body).status_code == 401
    assert client.post("/v1/panels", json=body, headers={"X-API-Key": READ_KEY}).status_code == 403
    assert client.post("/v1/panels", json=body, headers={"X-API-Key": "guess"}).status_code == 403
    assert client.get("/v1/panels", headers={"X-API-Key": "guess"}).status_code == 403
    assert client.get("/v1/panels", headers={"X-API-Key": READ_KEY}).status_code == 200
    assert client.get("/v1/panels", params={"serial": "AUTH-1"}).json()["count"] == 0
    missing = client.get("/v1/panels/999999")
    assert missing.status_code == 404 and missing.json()["error"] == "NotFoundError"


def _read_png16(data: bytes) -> np.ndarray:
    width, height, rows, info = png.Reader(file=io.BytesIO(data)).asRGB()
    assert info["bitdepth"] == 16
    return np.vstack([np.asarray(r, dtype=np.uint16) for r in rows]).reshape(height, width, 3)


def test_correction_jobs_decisions_artifacts_and_lot_yield(client):
    lot = "LOT-YIELD"
    maps = {"Y-CLEAN": DefectMap(160, 90), "Y-PASS": small_map(10, seed=11), "Y-FAIL": small_map(100, seed=12)}
    panels = {serial: register(client, serial, lot, m).json() for serial, m in maps.items()}
    before = client.get(f"/v1/lots/{lot}").json()
    assert (before["panels"], before["iso_pass"], before["pending"]) == (3, 1, 2)

    jobs = {}
    for serial, panel in panels.items():
        answer = client.post(f"/v1/panels/{panel['id']}/corrections", headers=WRITE)
        assert answer.status_code == 202, answer.text
        jobs[serial] = answer.json()
        repeat = client.post(f"/v1/panels/{panel['id']}/corrections", headers=WRITE)
        assert repeat.status_code == 202 or repeat.json()["id"] == jobs[serial]["id"]
    done = {serial: wait_job(client, job["id"]) for serial, job in jobs.items()}
    assert {s: j["status"] for s, j in done.items()} == dict.fromkeys(maps, "succeeded"), done
    assert {s: j["passed"] for s, j in done.items()} == {"Y-CLEAN": True, "Y-PASS": True, "Y-FAIL": False}
    policy = client.get("/v1/policy").json()
    for job in done.values():
        assert job["policy"] == policy and len(job["result"]["cases"]) == 2
    assert done["Y-FAIL"]["decision"]["reasons"] and done["Y-FAIL"]["decision"]["worst_psnr_db"] < 40

    # Artifacts: the corrected panel keeps every defective sub-pixel at its stuck value (D m = d).
    job = done["Y-FAIL"]
    corrected = np.load(io.BytesIO(client.get(job["artifacts"]["corrected.npy"]).content))
    assert corrected.shape == (90, 160, 3) and corrected.dtype == np.float32
    defects = maps["Y-FAIL"]
    np.testing.assert_array_equal(corrected[defects.fixed_mask], defects.fixed_values[defects.fixed_mask])
    png16 = _read_png16(client.get(job["artifacts"]["corrected.png"]).content)
    np.testing.assert_allclose(png16 / 65535.0, np.clip(corrected, 0, 1), atol=1e-4)
    assert client.get(job["artifacts"]["retina_corrected.png"]).headers["content-type"] == "image/png"
    assert client.get(f"/v1/jobs/{job['id']}/artifacts/secrets.txt").status_code == 404

    record = client.get(f"/v1/panels/{panels['Y-PASS']['id']}").json()
    assert record["decided_job"]["id"] == done["Y-PASS"]["id"] and record["passes_after_correction"] is True
    after = client.get(f"/v1/lots/{lot}").json()
    assert after == {"lot": lot, "panels": 3, "iso_pass": 1, "corrected_pass": 2, "corrected_fail": 1,
                     "pending": 0, "iso_yield": pytest.approx(1 / 3), "corrected_yield": pytest.approx(2 / 3),
                     "by_class": {"I": 1, "worse than IV": 2}}
    assert any(entry["lot"] == lot for entry in client.get("/v1/lots").json()["data"])


def test_list_filters_and_pagination(client):
    for i in range(5):
        assert register(client, f"PAGE-{i}", "LOT-PAGE", small_map(1, seed=100 + i)).status_code == 201
    seen = []
    for skip in (0, 2, 4):
        page = client.get("/v1/panels", params={"lot": "LOT-PAGE", "skip": skip, "limit": 2}).json()
        assert page["count"] == 5
        seen += [p["serial"] for p in page["data"]]
    assert sorted(seen) == [f"PAGE-{i}" for i in range(5)]
    assert seen == sorted(seen, reverse=True)  # newest first
    classes = client.get("/v1/panels", params={"lot": "LOT-PAGE", "iso_class": "worse than IV"}).json()
    assert classes["count"] == sum(small_map(1, seed=100 + i).classify().iso_class == "worse than IV"
                                   for i in range(5))
    assert client.get("/v1/panels", params={"limit": 0}).status_code == 422
    assert client.get("/v1/geometries").json()["count"] >= 2
