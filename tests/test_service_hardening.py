"""Issue 14: each input that broke the service gets a specific 4xx, on SQLite and on PostgreSQL.

Against a real ``defectfix serve`` on 127.0.0.1. For every numbered defect of the issue the
answer is a 4xx JSON body naming the problem, the keep-alive connection it came on still serves
the next request (checked on one raw socket, which never reconnects), and nothing is stored.
Then: the API key is checked before a body is read; 30 concurrent correction requests per panel
leave one job per panel (and the database itself refuses a second active job); a 15 MB CSV of
1.8 M rows for a 160 x 90 panel is refused while it streams in, with the server's time and peak
memory measured (``benchmarks/results/service_oversize.{csv,md}`` with
DEFECTFIX_RECORD_RESULTS=1); security headers are on every answer.
"""

import asyncio
import csv
import json
import os
import platform
import threading
import time

import httpx
import pytest
import sqlalchemy as sa

from defectfix.defects import Defect, DefectMap
from service_helpers import RESULTS, RawConnection, WRITE, WRITE_KEY, process_memory_kib, register, \
    reset_peak_memory, running_service_on, small_map

pytestmark = pytest.mark.timeout(300)

JSON = {"Content-Type": "application/json", "X-API-Key": WRITE_KEY}


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def server(request, tmp_path_factory):
    data_dir = tmp_path_factory.mktemp(f"hardening-{request.param}")
    env = {"DEFECTFIX_WORKER_BACKEND": "none"}  # correction jobs stay queued: the race is on the queue
    with running_service_on(request.param, data_dir, env=env) as srv:
        yield srv


@pytest.fixture
def client(server):
    with server.client() as c:
        yield c


def _stored(client, serial: str) -> int:
    return client.get("/v1/panels", params={"serial": serial, "latest_only": False}).json()["count"]


def _body(serial: str, *, width="160", height="90", x="3", y="4") -> bytes:
    """A POST /v1/panels body with the numbers as raw JSON text (so NaN or 1e400 go through as written)."""
    return (f'{{"serial": "{serial}", "lot": "LOT-H", "geometry": "small", "defect_map": {{'
            f'"format": "defectfix-defect-map", "version": 1, "width": {width}, "height": {height}, "defects": '
            f'[{{"x": {x}, "y": {y}, "type": 1}}, {{"x": 5, "y": 6, "type": 2}}]}}}}').encode()


def _multipart(fields: dict, filename: str, content: bytes, boundary: str = "defectfix-test-boundary") -> tuple:
    parts = [f'--{boundary}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode()
             for k, v in fields.items()]
    parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="defect_map"; filename="{filename}"\r\n'
                 f'Content-Type: application/octet-stream\r\n\r\n'.encode() + content + b"\r\n")
    body = b"".join(parts) + f"--{boundary}--\r\n".encode()
    return body, {"Content-Type": f"multipart/form-data; boundary={boundary}", "X-API-Key": WRITE_KEY}


def _upload(serial: str, filename: str, content: bytes):
    return _multipart({"serial": serial, "lot": "LOT-H", "geometry": "small"}, filename, content)


def _refused_on_a_kept_connection(server, method, path, body, headers, status, words):
    """One bad request then a good one on the same socket: the 4xx names the problem, the socket lives."""
    with RawConnection(server.port) as connection:
        code, answer_headers, answer = connection.request(method, path, body, headers)
        assert code == status, answer[:500]
        assert answer_headers["content-type"].startswith("application/json")
        detail = json.dumps(json.loads(answer))
        for word in words:
            assert word.lower() in detail.lower(), detail
        assert not connection.closed_by_server, "the server closed the keep-alive connection"
        code, _, health = connection.request("GET", "/v1/health")
        assert code == 200 and json.loads(health)["status"] == "ok"
    return json.loads(answer)


# --------------------------------------------------------------------------------------------
# 1. Non-finite numbers in a JSON body
# --------------------------------------------------------------------------------------------

NON_FINITE = {
    "NaN width": (dict(width="NaN"), ["NaN", "RFC 8259"]),
    "Infinity height": (dict(height="Infinity"), ["Infinity"]),
    "-Infinity coordinate": (dict(y="-Infinity"), ["Infinity"]),
    "1e400 width": (dict(width="1e400"), ["1e400", "out of range"]),
    "1e400 coordinate": (dict(x="1e400"), ["1e400"]),
}


@pytest.mark.parametrize("case", list(NON_FINITE))
def test_1_non_finite_numbers_get_400_and_the_connection_stays_usable(server, client, case):
    numbers, words = NON_FINITE[case]
    serial = f"NF-{list(NON_FINITE).index(case)}"
    answer = _refused_on_a_kept_connection(server, "POST", "/v1/panels", _body(serial, **numbers), JSON, 400, words)
    assert answer["error"] == "MalformedBody"
    assert _stored(client, serial) == 0


def test_1_finite_but_wrong_numbers_get_422_without_echoing_unencodable_input(server, client):
    answer = _refused_on_a_kept_connection(server, "POST", "/v1/panels", _body("NF-F", x="2.5"), JSON, 422,
                                           ["valid integer"])
    assert answer["detail"][0]["loc"] == ["body", "defect_map", "defects", 0, "x"]
    assert answer["detail"][0]["input"] == 2.5
    assert _stored(client, "NF-F") == 0


# --------------------------------------------------------------------------------------------
# 2. A huge panel size
# --------------------------------------------------------------------------------------------


def test_2_huge_width_in_a_json_body_is_422(server, client):
    answer = _refused_on_a_kept_connection(server, "POST", "/v1/panels", _body("HUGE-1", width=str(2**64 + 1)),
                                           JSON, 422, ["less than or equal to 65535"])
    assert answer["detail"][0]["loc"] == ["body", "defect_map", "width"]
    assert _stored(client, "HUGE-1") == 0


@pytest.mark.parametrize("fmt", ["csv", "json"])
def test_2_huge_width_in_an_uploaded_file_is_422(server, client, fmt):
    if fmt == "csv":
        content = b"# width=100000000000000000000\n# height=90\nx,y,type,channel,state\n1,1,1,,\n2,2,1,,\n"
        words = ["width=100000000000000000000", "160 x 90"]
    else:
        content = json.dumps({"width": 10**20, "height": 90, "defects": [{"x": 1, "y": 1, "type": 1},
                                                                         {"x": 2, "y": 2, "type": 1}]}).encode()
        words = ["100000000000000000000 x 90", "160 x 90"]
    body, headers = _upload(f"HUGE-{fmt}", f"map.{fmt}", content)
    answer = _refused_on_a_kept_connection(server, "POST", "/v1/panels/upload", body, headers, 422, words)
    assert answer["error"] == "DefectMapError"
    assert _stored(client, f"HUGE-{fmt}") == 0


# --------------------------------------------------------------------------------------------
# 3. Deeply nested JSON
# --------------------------------------------------------------------------------------------


def test_3_deeply_nested_json_file_is_422_and_body_is_400(server, client):
    body, headers = _upload("DEEP-1", "map.json", b"[" * 100_000)
    answer = _refused_on_a_kept_connection(server, "POST", "/v1/panels/upload", body, headers, 422,
                                           ["malformed JSON", "nests JSON too deeply"])
    assert answer["error"] == "DefectMapError"
    _refused_on_a_kept_connection(server, "POST", "/v1/panels", b"[" * 100_000, JSON, 400, ["too deeply"])
    deep_field = _body("DEEP-2").replace(b'"lot"', b'"extra": ' + b"[" * 5000 + b"]" * 5000 + b', "lot"')
    _refused_on_a_kept_connection(server, "POST", "/v1/panels", deep_field, JSON, 400, ["too deeply"])
    assert _stored(client, "DEEP-1") == 0 and _stored(client, "DEEP-2") == 0


# --------------------------------------------------------------------------------------------
# 4. One active correction job per panel, under concurrency
# --------------------------------------------------------------------------------------------


async def _concurrent_corrections(url: str, panel_ids: list[int], per_panel: int):
    limits = httpx.Limits(max_connections=len(panel_ids) * per_panel)
    async with httpx.AsyncClient(base_url=url, timeout=60.0, limits=limits) as client:
        async def one(panel_id):
            answer = await client.post(f"/v1/panels/{panel_id}/corrections", headers=WRITE)
            return panel_id, answer.status_code, answer.json()

        return await asyncio.gather(*(one(p) for p in panel_ids for _ in range(per_panel)))


def test_4_concurrent_correction_requests_leave_one_job_per_panel(server, client):
    panel_ids = [register(client, f"RACE-{i}", "LOT-RACE", small_map(10, seed=300 + i)).json()["id"]
                 for i in range(5)]
    answers = asyncio.run(_concurrent_corrections(server.url, panel_ids, 30))
    for panel_id in panel_ids:
        mine = [(code, body) for p, code, body in answers if p == panel_id]
        assert sorted(code for code, _ in mine) == [200] * 29 + [202], [b for c, b in mine if c not in (200, 202)]
        assert {body["id"] for _, body in mine} == {mine[0][1]["id"]}  # every caller got the one job
        stored = client.get("/v1/jobs", params={"panel_id": panel_id}).json()
        assert stored["count"] == 1 and stored["data"][0]["status"] == "queued"


def test_4_the_database_itself_refuses_a_second_active_job(server, client):
    panel_id = register(client, "RACE-DB", "LOT-RACE", small_map(1, seed=399)).json()["id"]
    job = client.post(f"/v1/panels/{panel_id}/corrections", headers=WRITE).json()
    url = server.database_url or f"sqlite:///{server.data_dir / 'defectfix.db'}"
    engine = sa.create_engine(url)
    try:
        columns = ("panel_id, status, attempts, spec, policy_id, created_at")
        insert = sa.text(f"INSERT INTO jobs ({columns}) SELECT panel_id, :status, 0, spec, policy_id, created_at "
                         "FROM jobs WHERE id = :id")
        for status in ("queued", "running"):
            with pytest.raises(sa.exc.IntegrityError), engine.begin() as connection:
                connection.execute(insert, {"id": job["id"], "status": status})
        with engine.begin() as connection:  # finished jobs are not limited
            connection.execute(insert, {"id": job["id"], "status": "failed"})
    finally:
        engine.dispose()
    assert client.get("/v1/jobs", params={"panel_id": panel_id}).json()["count"] == 2


# --------------------------------------------------------------------------------------------
# 5. Memory and CPU amplification; authentication before the body
# --------------------------------------------------------------------------------------------

ROWS = 1_800_000


def _oversize_csv() -> bytes:
    """The issue's body: a 160 x 90 panel's CSV of 1.8 M rows (about 15 MB)."""
    rows = b"".join(b"%d,%d,1,,\n" % (i % 10, (i // 10) % 9) for i in range(ROWS))  # 8 bytes a row
    return b"# width=160\n# height=90\nx,y,type,channel,state\n" + rows


def _timed_post(port, path, body, headers, out, index):
    start = time.perf_counter()
    with RawConnection(port, timeout=120) as connection:
        code, _, answer = connection.request("POST", path, body, headers)
        health = connection.request("GET", "/v1/health")[0]
        out[index] = (code, json.loads(answer), time.perf_counter() - start, health)


def _measure(server, body, headers, concurrent: int):
    pid = server.process.pid
    reset = reset_peak_memory(pid)
    before = process_memory_kib(pid)
    results = [None] * concurrent
    threads = [threading.Thread(target=_timed_post, args=(server.port, "/v1/panels/upload", body, headers,
                                                           results, i)) for i in range(concurrent)]
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=200)
    wall = time.perf_counter() - start
    after = process_memory_kib(pid)
    peak_growth = (after["VmHWM"] - before["VmRSS"]) / 1024 if reset else None
    return results, wall, peak_growth, before["VmRSS"] / 1024


def _record(backend, rows):
    RESULTS.mkdir(parents=True, exist_ok=True)
    with open(RESULTS / f"service_oversize_{backend}.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    machine = f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}"
    lines = [f"# Oversize defect list ({backend})\n",
             f"`POST /v1/panels/upload` of a 160 x 90 panel's CSV with {ROWS:,} rows (the issue's 15 MB body; "
             "the panel has 43,200 sub-pixels, the service's default max_defects is 100,000), to one "
             f"`defectfix serve` over loopback. Written by `tests/test_service_hardening.py` on {machine}. "
             "Before issue 14 the server took 21-23 s and 500-780 MB of RSS per request (2.1 GB for four).\n",
             "| case | concurrent | status | wall (s) | slowest request (s) | server peak RSS growth (MiB) | "
             "server RSS before (MiB) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['concurrent']} | {r['status']} | {r['wall_s']} | {r['slowest_s']} | "
                     f"{r['peak_rss_growth_mib']} | {r['rss_before_mib']} |")
    (RESULTS / f"service_oversize_{backend}.md").write_text("\n".join(lines) + "\n")


def test_5_oversize_defect_list_is_refused_while_streaming_with_bounded_time_and_memory(server, client):
    backend = "postgresql" if server.database_url else "sqlite"
    payload = _oversize_csv()
    assert 14e6 < len(payload) < 16 * 1024 * 1024
    body, headers = _upload("BIG-1", "map.csv", payload)
    rows = []
    for case, request_headers, concurrent, status in (
            ("write key", headers, 1, 413), ("write key", headers, 4, 413),
            ("no key", {k: v for k, v in headers.items() if k != "X-API-Key"}, 4, 401)):
        results, wall, growth, rss = _measure(server, body, request_headers, concurrent)
        for code, answer, seconds, health in results:
            assert code == status, answer
            assert health == 200  # the connection still serves the next request
        if status == 413:
            assert answer["error"] == "TooManyDefects" and "max_defects" in answer["detail"], answer
        slowest = max(r[2] for r in results)
        rows.append({"case": case, "concurrent": concurrent, "status": status, "wall_s": round(wall, 3),
                     "slowest_s": round(slowest, 3),
                     "peak_rss_growth_mib": None if growth is None else round(growth, 1),
                     "rss_before_mib": round(rss, 1)})
        print(f"\n{backend} oversize {case} x{concurrent}: {status} in {slowest:.2f} s, peak RSS +{growth} MiB")
        assert slowest < 10.0  # was 21-23 s; about 0.1-0.5 s here (the upload itself over loopback)
        if growth is not None:
            assert growth < 64 * concurrent  # was 500-780 MB each; a few MiB here
    assert _stored(client, "BIG-1") == 0
    _record(backend, rows)


def test_5_a_map_with_more_defects_than_the_panel_has_sub_pixels_is_refused(server, client):
    # 50,000 rows: under the service's max_defects (100,000), over the panel's 3 x 160 x 90 = 43,200
    rows = b"".join(b"%d,%d,3,r,1\n" % (i % 160, (i // 160) % 90) for i in range(50_000))
    body, headers = _upload("MANY-1", "map.csv", b"x,y,type,channel,state\n" + rows)
    _refused_on_a_kept_connection(server, "POST", "/v1/panels/upload", body, headers, 422,
                                  ["50001 lines", "43200 defect rows"])
    entries = ",".join('{"x": %d, "y": %d, "type": 3, "channel": "g", "state": 0}' % (i % 160, (i // 160) % 90)
                       for i in range(43_201))
    json_body = _body("MANY-2").replace(b'[{"x": 3, "y": 4, "type": 1}, {"x": 5, "y": 6, "type": 2}]',
                                        f"[{entries}]".encode())
    _refused_on_a_kept_connection(server, "POST", "/v1/panels", json_body, JSON, 422,
                                  ["43201 defects", "more than the 43200"])
    assert _stored(client, "MANY-1") == 0 and _stored(client, "MANY-2") == 0


@pytest.mark.parametrize("path", ["/v1/panels", "/v1/panels/upload"])
def test_5_the_key_is_checked_before_the_body_is_read(server, path):
    """The server answers 401/403 with most of a declared 15 MB body never sent."""
    for headers, status in (({}, 401), ({"X-API-Key": "guess"}, 403)):
        with RawConnection(server.port, timeout=10) as connection:
            connection.send("POST", path, b"{" * 1024, {"Content-Type": "application/json", **headers},
                            content_length=15_000_000)
            start = time.perf_counter()
            code, _, answer = connection.read_response()
            assert code == status, answer
            assert time.perf_counter() - start < 5.0


# --------------------------------------------------------------------------------------------
# 7. Undecodable bodies, extra fields, media types; security headers
# --------------------------------------------------------------------------------------------


def test_7_undecodable_bodies_are_400_extra_fields_422_wrong_media_415(server, client):
    _refused_on_a_kept_connection(server, "POST", "/v1/panels", b"\xff\xfe{}", JSON, 400, ["not UTF-8"])
    _refused_on_a_kept_connection(server, "POST", "/v1/panels", _body("UND-1")[:-3], JSON, 400,
                                  ["not valid JSON", "line 1"])
    extra = _refused_on_a_kept_connection(server, "POST", "/v1/panels",
                                          _body("UND-2").replace(b'"lot"', b'"colour": "red", "lot"'), JSON, 422,
                                          ["extra"])
    assert extra["detail"][0]["loc"] == ["body", "colour"]
    body, headers = _upload("UND-3", "map.csv", b"x,y,type,channel,state\n1,1,1,,\n")
    broken = body.replace(b"--defectfix-test-boundary--", b"--another-boundary--")
    _refused_on_a_kept_connection(server, "POST", "/v1/panels/upload", broken, headers, 400, ["multipart"])
    unknown_field = _multipart({"serial": "UND-4", "lot": "LOT-H", "geometry": "small", "colour": "red"},
                               "map.csv", b"x,y,type,channel,state\n1,1,1,,\n")
    _refused_on_a_kept_connection(server, "POST", "/v1/panels/upload", *unknown_field, 422, ["colour"])
    _refused_on_a_kept_connection(server, "POST", "/v1/panels", _body("UND-5"),
                                  {"Content-Type": "text/plain", "X-API-Key": WRITE_KEY}, 415, ["application/json"])
    for serial in ("UND-1", "UND-2", "UND-3", "UND-4", "UND-5"):
        assert _stored(client, serial) == 0
    # and a good body on the same kind of connection is stored
    assert client.post("/v1/panels", content=_body("UND-OK"), headers=JSON).status_code == 201


def test_7_openapi_states_constraints_statuses_and_forbids_extra_fields(client):
    document = client.get("/v1/openapi.json").json()
    schemas = document["components"]["schemas"]
    width = schemas["DefectMapDocument"]["properties"]["width"]
    assert (width["minimum"], width["maximum"]) == (1, 65535)
    assert schemas["PanelCreate"]["additionalProperties"] is False
    assert schemas["DefectEntry"]["additionalProperties"] is False
    post = document["paths"]["/v1/panels"]["post"]
    assert post["requestBody"]["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/PanelCreate"}
    assert {"200", "201", "400", "401", "403", "409", "413", "415", "422"} <= set(post["responses"])
    upload = document["paths"]["/v1/panels/upload"]["post"]
    assert {"200", "201", "400", "401", "403", "409", "413", "415", "422"} <= set(upload["responses"])
    assert "multipart/form-data" in upload["requestBody"]["content"]


@pytest.mark.parametrize("method,path", [("GET", "/dashboard"), ("GET", "/dashboard/login"), ("GET", "/v1/panels"),
                                         ("GET", "/v1/panels/999999"), ("GET", "/v1/openapi.json"),
                                         ("POST", "/v1/panels"), ("GET", "/v1/docs"),
                                         ("GET", "/dashboard/static/dashboard.css")])
def test_7_security_headers_on_every_answer(client, method, path):
    answer = client.request(method, path, headers={"Content-Type": "application/json"}, content=b"{")
    assert answer.headers["x-frame-options"] == "DENY"
    assert answer.headers["x-content-type-options"] == "nosniff"
    csp = answer.headers["content-security-policy"]
    assert "frame-ancestors 'none'" in csp and "default-src 'none'" in csp
    if path != "/v1/docs":
        assert "script-src" not in csp and "unsafe-inline" not in csp  # no script at all on the dashboard


def test_a_good_map_still_registers_in_every_format(client):
    defects = DefectMap(160, 90, [Defect.hot(3, 4), Defect.dead(100, 50), Defect.stuck(20, 80, "b", 1)])
    digests = set()
    for fmt in ("json", "csv", "png"):
        answer = client.post("/v1/panels/upload", headers=WRITE, files={"defect_map": (f"m.{fmt}", defects.to_bytes(fmt))},
                             data={"serial": "GOOD-1", "lot": "LOT-H", "geometry": "small"})
        assert answer.status_code in (200, 201), answer.text
        digests.add(answer.json()["map_digest"])
    assert len(digests) == 1 and _stored(client, "GOOD-1") == 1
