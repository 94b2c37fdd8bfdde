"""Restarts: a server SIGKILLed during a job, and a policy changed between runs (SQLite file)."""

import sqlite3
import time

import pytest

from service_helpers import WRITE, ServiceProcess, register, small_map, wait_job

pytestmark = pytest.mark.timeout(300)

# A job long enough (a few seconds) to be stopped in the middle: 3 pupils x 2 images x 20 iterations.
SLOW_JOBS = {
    "DEFECTFIX_CORRECTION__PUPIL_OFFSETS_MM": "[[0, 0], [1, 0], [-1, 0]]",
    "DEFECTFIX_CORRECTION__TEST_IMAGES": '["astronaut", "rocket"]',
    "DEFECTFIX_CORRECTION__ITERATIONS": "20",
    "DEFECTFIX_JOB_LEASE_S": "2",
}


def _wait_status(client, job_id, status, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] == status:
            return job
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} never reached {status!r}: {job}")


def _stored_job(database, job_id):
    with sqlite3.connect(database) as db:
        return db.execute("SELECT status, attempts FROM jobs WHERE id = ?", (job_id,)).fetchone()


def test_sigkill_during_a_job_then_restart_completes_it_once(tmp_path):
    server = ServiceProcess(tmp_path / "svc", env=SLOW_JOBS)
    database = tmp_path / "svc" / "defectfix.db"
    try:
        server.start()
        with server.client() as client:
            panels = [register(client, f"KILL-{i}", "LOT-KILL", small_map(10, seed=20 + i)).json()
                      for i in range(3)]
            job = client.post(f"/v1/panels/{panels[0]['id']}/corrections", headers=WRITE).json()
            _wait_status(client, job["id"], "running")
        server.stop()  # graceful: the running job goes back to the queue, its attempt refunded
        assert _stored_job(database, job["id"]) == ("queued", 0)

        server.start()
        with server.client() as client:
            assert _wait_status(client, job["id"], "running")["attempts"] == 1
        server.kill()  # a crash in the middle of the job
        assert server.wait_group_gone(), "the job's pool process outlived the killed server"
        assert _stored_job(database, job["id"]) == ("running", 1)

        server.start()
        with server.client() as client:
            done = wait_job(client, job["id"], timeout=120)
            assert done["status"] == "succeeded" and done["attempts"] == 2, done
            assert len(done["result"]["cases"]) == 6
            stored = client.get("/v1/panels", params={"lot": "LOT-KILL", "latest_only": False}).json()
            assert sorted(p["serial"] for p in stored["data"]) == ["KILL-0", "KILL-1", "KILL-2"]
            assert sorted(p["id"] for p in stored["data"]) == sorted(p["id"] for p in panels)
            jobs = client.get("/v1/jobs").json()
            assert jobs["count"] == 1 and jobs["data"][0]["id"] == job["id"]
            assert client.get(done["artifacts"]["corrected.npy"]).status_code == 200
        artifacts = tmp_path / "svc" / "artifacts"
        assert [p.name for p in (artifacts / "jobs").iterdir()] == [str(job["id"])]
        assert list((artifacts / ".staging").iterdir()) == []
    finally:
        server.stop()
    assert not server.group_alive()


def test_a_policy_change_does_not_rewrite_recorded_decisions(tmp_path):
    data_dir = tmp_path / "svc"
    strict = ServiceProcess(data_dir)
    try:
        strict.start()
        with strict.client() as client:
            panel = register(client, "POL-1", "LOT-POL", small_map(100, seed=31)).json()
            first = client.post(f"/v1/panels/{panel['id']}/corrections", headers=WRITE).json()
            first = wait_job(client, first["id"])
            assert first["passed"] is False and first["policy"]["rule"]["min_corrected_psnr_db"] == 40
            yield_before = client.get("/v1/lots/LOT-POL").json()
    finally:
        strict.stop()
    with sqlite3.connect(data_dir / "defectfix.db") as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"

    lenient = ServiceProcess(data_dir, env={"DEFECTFIX_POLICY__MIN_CORRECTED_PSNR_DB": "30"})
    try:
        lenient.start()
        with lenient.client() as client:
            policy = client.get("/v1/policy").json()
            assert policy["rule"]["min_corrected_psnr_db"] == 30 and policy["id"] != first["policy"]["id"]
            assert client.get(f"/v1/jobs/{first['id']}").json() == first  # history as recorded
            assert client.get("/v1/lots/LOT-POL").json() == yield_before
            again = client.post(f"/v1/panels/{panel['id']}/corrections", headers=WRITE).json()
            again = wait_job(client, again["id"])
            assert again["passed"] is True and again["policy"] == policy
            after = client.get("/v1/lots/LOT-POL").json()
            assert (yield_before["corrected_pass"], after["corrected_pass"]) == (0, 1)
            assert client.get(f"/v1/jobs/{first['id']}").json()["passed"] is False
    finally:
        lenient.stop()
