"""schemathesis against the served OpenAPI: generated requests never get a 5xx.

Every operation, on a SQLite file and on PostgreSQL (whose stricter types are where a 5xx would
hide: NUL characters, integers past 32 bits). Examples are bounded so the run stays short; the
server runs no worker ('none' backend), so generated correction requests only queue.
"""

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, settings

from defectfix.defects import Defect, DefectMap
from service_helpers import WRITE, postgres_database, register, require_postgres, running_service

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def api_server(request, tmp_path_factory):
    data_dir = tmp_path_factory.mktemp(f"schema-{request.param}")
    env = {"DEFECTFIX_WORKER_BACKEND": "none", "DEFECTFIX_MAX_REQUEST_BYTES": str(256 * 1024)}

    def seeded(srv):
        with srv.client() as client:  # so that generated ids and names sometimes exist
            panel = register(client, "S1", "L1", DefectMap(160, 90, [Defect.hot(1, 2)])).json()
            client.post(f"/v1/panels/{panel['id']}/corrections", headers=WRITE)
        return srv

    if request.param == "sqlite":
        with running_service(data_dir, env=env) as srv:
            yield seeded(srv)
    else:
        with postgres_database(require_postgres()) as url, running_service(data_dir, database_url=url,
                                                                           env=env) as srv:
            yield seeded(srv)


@pytest.fixture(scope="module")
def api_schema(api_server):
    return schemathesis.openapi.from_url(f"{api_server.url}/v1/openapi.json")


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
@settings(max_examples=20, deadline=None, phases=[Phase.explicit, Phase.generate],
          suppress_health_check=list(HealthCheck))
def test_generated_requests_get_no_server_error(case, api_server):
    response = case.call(base_url=api_server.url, headers=WRITE, timeout=20)
    assert response.status_code < 500, (
        f"{case.method} {case.formatted_path} -> {response.status_code}: {response.text[:800]}")
    if response.status_code >= 400:
        assert "application/json" in str(response.headers.get("content-type")), response.text[:300]
