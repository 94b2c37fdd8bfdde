"""A bounded loopback burst: 200 concurrent panel submissions lose nothing and duplicate nothing.

180 distinct serials plus 20 identical re-submissions, all in flight at once, against a real
server on a SQLite file and on PostgreSQL. Throughput and latency percentiles go to
``benchmarks/results/service_load_<backend>.{csv,md}``.
"""

import asyncio
import csv
import json
import os
import platform
import time

import httpx
import numpy as np
import pytest

from service_helpers import RESULTS, WRITE, postgres_database, require_postgres, running_service, small_map

pytestmark = pytest.mark.timeout(300)

REQUESTS, UNIQUE = 200, 180


async def _burst(url: str, bodies: list[bytes]):
    limits = httpx.Limits(max_connections=len(bodies), max_keepalive_connections=len(bodies))
    headers = {**WRITE, "content-type": "application/json"}
    async with httpx.AsyncClient(base_url=url, timeout=60.0, limits=limits) as client:
        async def one(body):
            start = time.perf_counter()
            answer = await client.post("/v1/panels", content=body, headers=headers)
            return answer.status_code, answer.json(), time.perf_counter() - start

        start = time.perf_counter()
        results = await asyncio.wait_for(asyncio.gather(*(one(b) for b in bodies)), timeout=180)
        return results, time.perf_counter() - start


def _write_results(backend: str, wall: float, latencies: np.ndarray, statuses: dict, load: float):
    RESULTS.mkdir(parents=True, exist_ok=True)
    row = {
        "backend": backend, "requests": REQUESTS, "concurrency": REQUESTS, "distinct_serials": UNIQUE,
        "wall_s": round(wall, 3), "throughput_rps": round(REQUESTS / wall, 1),
        "p50_ms": round(1000 * float(np.percentile(latencies, 50)), 1),
        "p99_ms": round(1000 * float(np.percentile(latencies, 99)), 1),
        "max_ms": round(1000 * float(latencies.max()), 1),
        "created_201": statuses.get(201, 0), "repeat_200": statuses.get(200, 0),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "load_avg_1min_before": round(load, 2),
    }
    with open(RESULTS / f"service_load_{backend}.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        writer.writeheader()
        writer.writerow(row)
    (RESULTS / f"service_load_{backend}.md").write_text(
        f"# Service load test ({backend})\n\n"
        f"{REQUESTS} concurrent `POST /v1/panels` (JSON, 160 x 90 'small' panels, 10x class IV maps) "
        f"from one asyncio client over loopback to one `defectfix serve` process; {UNIQUE} distinct "
        f"serials and {REQUESTS - UNIQUE} identical re-submissions. Written by "
        f"`tests/test_service_load.py` on {row['machine']}; the machine's 1-minute load average "
        f"before the burst was {row['load_avg_1min_before']} (other work on the machine slows it).\n\n"
        "| backend | requests | wall (s) | throughput (req/s) | p50 (ms) | p99 (ms) | max (ms) | 201 | 200 |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
        f"| {backend} | {REQUESTS} | {row['wall_s']} | {row['throughput_rps']} | {row['p50_ms']} | "
        f"{row['p99_ms']} | {row['max_ms']} | {row['created_201']} | {row['repeat_200']} |\n")
    return row


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_burst_of_200_concurrent_submissions_loses_nothing(backend, tmp_path):
    maps = [small_map(10, seed=1000 + i) for i in range(UNIQUE)]
    documents = [{"serial": f"LOAD-{i:03d}", "lot": "LOT-LOAD", "geometry": "small",
                  "defect_map": m.to_json_dict()} for i, m in enumerate(maps)]
    documents += documents[:REQUESTS - UNIQUE]  # re-submissions, in flight with their originals
    bodies = [json.dumps(d).encode() for d in documents]
    load = [0.0]

    def run(srv):
        load[0] = os.getloadavg()[0]
        results, wall = asyncio.run(_burst(srv.url, bodies))
        with srv.client() as client:
            stored = client.get("/v1/panels", params={"lot": "LOT-LOAD", "latest_only": False, "limit": 500}).json()
            lot = client.get("/v1/lots/LOT-LOAD").json()
        return results, wall, stored, lot

    if backend == "sqlite":
        with running_service(tmp_path / "svc", env={"DEFECTFIX_WORKER_BACKEND": "none"}) as srv:
            results, wall, stored, lot = run(srv)
    else:
        admin = require_postgres()
        with postgres_database(admin) as url, running_service(
                tmp_path / "svc", database_url=url, env={"DEFECTFIX_WORKER_BACKEND": "none"}) as srv:
            results, wall, stored, lot = run(srv)

    statuses = {}
    for code, _, _ in results:
        statuses[code] = statuses.get(code, 0) + 1
    assert statuses == {201: UNIQUE, 200: REQUESTS - UNIQUE}, [r[1] for r in results if r[0] not in (200, 201)][:3]
    ids = {}
    for (code, body, _), document in zip(results, documents):
        assert ids.setdefault(document["serial"], body["id"]) == body["id"]  # a repeat gets the original
        assert body["revision"] == 1
    assert stored["count"] == UNIQUE and sorted(p["serial"] for p in stored["data"]) == sorted(ids)
    assert lot["panels"] == UNIQUE and sum(lot["by_class"].values()) == UNIQUE
    row = _write_results(backend, wall, np.array([r[2] for r in results]), statuses, load[0])
    print(f"\n{backend}: {row['throughput_rps']} req/s, p50 {row['p50_ms']} ms, p99 {row['p99_ms']} ms")
