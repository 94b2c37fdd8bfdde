"""schemathesis against the served OpenAPI, with every check, as the pytest plugin and as the CLI.

Every operation, on a SQLite file and on PostgreSQL (whose stricter types are where a 5xx would
hide: NUL characters, integers past 32 bits). All of schemathesis's checks run: no server
error, status codes, content types, headers (Allow included) and bodies as documented,
schema-invalid data refused, schema-valid data accepted (except where ``schemathesis.toml``
says why not), authentication honoured. Examples are bounded so the run stays short; the server
runs no worker ('none' backend), so generated correction requests only queue.
"""

import subprocess
import sys
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, settings
from schemathesis.config import SchemathesisConfig

from defectfix.defects import Defect, DefectMap
from service_helpers import WRITE, WRITE_KEY, register, running_service_on

pytestmark = pytest.mark.timeout(600)

CONFIG = Path(__file__).with_name("schemathesis.toml")


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def api_server(request, tmp_path_factory):
    data_dir = tmp_path_factory.mktemp(f"schema-{request.param}")
    env = {"DEFECTFIX_WORKER_BACKEND": "none", "DEFECTFIX_MAX_REQUEST_BYTES": str(256 * 1024)}

    def seeded(srv):
        with srv.client() as client:  # so that generated ids and names sometimes exist
            panel = register(client, "S1", "L1", DefectMap(160, 90, [Defect.hot(1, 2)])).json()
            client.post(f"/v1/panels/{panel['id']}/corrections", headers=WRITE)
        return srv

    with running_service_on(request.param, data_dir, env=env) as srv:
        yield seeded(srv)


@pytest.fixture(scope="module")
def api_schema(api_server):
    return schemathesis.openapi.from_url(f"{api_server.url}/v1/openapi.json",
                                         config=SchemathesisConfig.from_path(CONFIG))


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
@settings(max_examples=20, deadline=None, phases=[Phase.explicit, Phase.generate],
          suppress_health_check=list(HealthCheck))
def test_generated_requests_pass_every_check(case, api_server):
    response = case.call_and_validate(base_url=api_server.url, headers=WRITE, timeout=20)
    if response.status_code >= 400:
        assert "application/json" in str(response.headers.get("content-type")), response.text[:300]


def test_schemathesis_cli_passes_every_check(api_server):
    """The CLI's phases (examples, coverage, fuzzing, stateful links) with ``--checks all``."""
    done = subprocess.run(
        [sys.executable, "-m", "schemathesis.cli", "--config-file", str(CONFIG), "run",
         f"{api_server.url}/v1/openapi.json", "--checks", "all", "-H", f"X-API-Key: {WRITE_KEY}",
         "--max-examples", "15", "--workers", "1", "--seed", "14", "--request-timeout", "20"],
        capture_output=True, text=True, timeout=500, stdin=subprocess.DEVNULL)
    assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-2000:]
    assert " passed" in done.stdout and "failures" not in done.stdout.split("SUMMARY")[-1], done.stdout[-3000:]
