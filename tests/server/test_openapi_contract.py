"""The OpenAPI document is exact (issue 25 item 5): schemathesis with every check against a real
server finds nothing, within a time budget; and one regression test per kind of mismatch it found
(undocumented status codes, requests the schema allows but the validation refuses, `Allow` on
405, responses that violated their schema).

The fuzz (`test_schemathesis_finds_nothing`) runs the schemathesis CLI (`-c all`: every phase,
every check) against this module's server, with the token. Left out of it, and why:

- the starts of long runs — POST /api/experiments, /api/sweeps, /api/identification: each accepted
  one is a batch run in the worker processes for seconds to minutes; their requests are covered by
  tests/server/test_experiments.py, test_sweeps.py, test_identification_api.py.

Configured, and why:

- the failed-token throttle answers the 4th wrong token of a client with 429 after a delay (by
  design, README "Access"; documented on every write): schemathesis' `ignored_auth` check sends
  many wrong tokens and expects 401/403, so this server's throttle counts none as beyond the free
  ones (tests/server/test_auth.py tests the throttle).
- a 422 is an accepted answer to a schema-valid request only where the validation goes beyond
  what a schema can say, documented on those routes (`CROSS_FIELD_422`): rules between fields or
  against the state in force (q_lead against the Q variant in force, a parameter_set that exists,
  sample_hz equal to the running rate, the slalom rider's speed) — GET /api/analysis/*,
  PATCH /api/config, PATCH /api/sim, POST /api/parameter-sets (`from_identification` of a run).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from server.api.auth import FailedAttempts
from tests.server.conftest import LiveServer, start_server, test_settings

TOKEN = "contract-test-token-0123456789abcdef"
FUZZ_BUDGET_S = 60.0
"""Wall-clock budget of the fuzz on the 2-vCPU machine, s: MAX_EXAMPLES keeps it within (≈ 25 s,
2026-12-24, ≈ 1 800 requests, most of them the coverage phase's boundary cases)."""
MAX_EXAMPLES = 10
"""Examples per operation in the fuzzing phase (the coverage phase adds its boundary cases)."""
EXCLUDED = r"^POST /api/(experiments|sweeps|identification)$"
"""The starts of long runs (module docstring); POST only: their GETs are fuzzed."""
CROSS_FIELD_422 = r"^/api/(analysis/.*|config|sim|parameter-sets)$"

CONFIG = f"""
[[operations]]
include-path-regex = "{CROSS_FIELD_422}"
checks.positive_data_acceptance.expected-statuses = ["2xx", "3xx", "401", "403", "404", "409", "422", "429", "5xx"]
"""


@pytest.fixture(scope="module")
def server() -> Iterator[LiveServer]:
    live, stop = start_server(test_settings(token=TOKEN), tcp_nodelay=True)  # ≈ 1 700 requests: no 40 ms each
    live.app.state.failed_tokens = FailedAttempts(free=10**9)  # module docstring: `ignored_auth`
    try:
        yield live
    finally:
        stop()


def _schemathesis() -> list[str]:
    exe = shutil.which("schemathesis") or shutil.which("st")
    if exe is None:
        pytest.skip("schemathesis is not installed (pip install -e '.[test]')")
    return [exe]


def test_schemathesis_finds_nothing(server: LiveServer, tmp_path: Path) -> None:
    config = tmp_path / "schemathesis.toml"
    config.write_text(CONFIG)
    cmd = [*_schemathesis(), "--config-file", str(config), "run", f"{server.url}/openapi.json",
           "-c", "all", "-H", f"Authorization: Bearer {TOKEN}",
           "--max-examples", str(MAX_EXAMPLES), "--seed", "25", "--exclude-name-regex", EXCLUDED,
           "--workers", "1",  # CPython 3.11's ast.parse is not thread-safe: hypothesis' lambda descriptions race
           "--suppress-health-check", "filter_too_much",  # GET /api/captures/{name:path}: few names are paths
           "--continue-on-failure", "--no-color", "--report-dir", str(tmp_path / "report")]
    # Bounded by MAX_EXAMPLES (≈ 25 s of FUZZ_BUDGET_S on the 2-vCPU machine); no timing is asserted
    # (README "Tests"), the timeout only stops a hung run.
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=4 * FUZZ_BUDGET_S,
                            env={**os.environ, "SCHEMATHESIS_TELEMETRY": "false"}, cwd=tmp_path)
    assert result.returncode == 0, f"schemathesis found failures:\n{result.stdout[-20000:]}\n{result.stderr[-2000:]}"


# --- regression tests, one per kind of mismatch -----------------------------------------------------


@pytest.fixture(scope="module")
def spec(server: LiveServer) -> dict:
    answer = server.client.get("/openapi.json")
    assert answer.status_code == 200
    return answer.json()


def _operations(spec: dict) -> Iterator[tuple[str, str, dict]]:
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            yield method.upper(), path, op


def test_every_operation_documents_the_shared_refusals(spec: dict) -> None:
    """403 (Host/Origin guard) everywhere; 401 and 429 on every write; 422 and 400 with a body;
    503 where a service may be down — each with the one error body."""
    writes = 0
    for method, path, op in _operations(spec):
        codes = set(op["responses"])
        assert "403" in codes, (method, path)
        if path.startswith("/api/") and method in {"POST", "PATCH", "DELETE"}:
            writes += 1
            assert {"401", "429"} <= codes, (method, path, codes)
        if not path.startswith(("/api/capture", "/view-info")):  # the capture service and the view need no loop
            assert "503" in codes, (method, path, codes)
        if "requestBody" in op:
            assert {"400", "422"} <= codes, (method, path, codes)
        for code in codes - {"200", "201", "202", "204"}:
            if path == "/healthz" and code == "503":
                continue  # its 503 is the health body
            schema = op["responses"][code]["content"]["application/json"]["schema"]
            assert schema == {"$ref": "#/components/schemas/RefusedOut"}, (method, path, code)
    assert writes > 15


def test_a_refusal_with_a_text_detail_matches_the_documented_422(server: LiveServer, spec: dict) -> None:
    """Was: 422 documented as FastAPI's HTTPValidationError (detail: a list) for a text detail."""
    answer = server.client.get("/api/analysis/stability", params={"parameter_set": "no_such_set_here"})
    assert answer.status_code == 422
    assert isinstance(answer.json()["detail"], str)
    op = spec["paths"]["/api/analysis/stability"]["get"]
    assert op["responses"]["422"]["content"]["application/json"]["schema"]["$ref"].endswith("/RefusedOut")
    assert spec["components"]["schemas"]["RefusedOut"]["properties"]["detail"] == {"title": "Detail"}  # any JSON


def test_writes_document_401(server: LiveServer, spec: dict) -> None:
    """Was: POST /api/status/timing/reset answered 401 undocumented."""
    assert server.client.post("/api/status/timing/reset").status_code == 401
    assert "401" in spec["paths"]["/api/status/timing/reset"]["post"]["responses"]


def test_an_unparsable_body_is_a_documented_400(server: LiveServer, spec: dict) -> None:
    answer = server.client.post("/api/capture", content=b"\x80\x81\x057",
                                headers={**server.auth(), "Content-Type": "application/json"})
    assert answer.status_code == 400
    assert "400" in spec["paths"]["/api/capture"]["post"]["responses"]


@pytest.mark.parametrize(("path", "documented"), [
    ("/api/config", {"GET", "PATCH"}),
    ("/api/sim", {"GET", "PATCH"}),
    ("/api/parameter-sets", {"GET", "POST"}),
    ("/api/parameter-sets/table_I", {"GET", "DELETE"}),
    ("/api/experiments/some-run", {"GET", "DELETE"}),
    ("/api/sweeps/some-sweep", {"GET", "DELETE"}),
])
def test_405_allows_every_method_of_the_path(server: LiveServer, path: str, documented: set[str]) -> None:
    """Was: `Allow` named the first route's methods only (FastAPI has a route per method)."""
    answer = server.client.request("OPTIONS", path)
    assert answer.status_code == 405
    allowed = {m.strip() for m in answer.headers["allow"].split(",")}
    assert allowed - {"HEAD"} == documented


def test_get_on_a_post_only_path_is_405(server: LiveServer) -> None:
    """Was: GET /api/identification/{id}/cancel matched GET /{id}/{name} and answered 422."""
    answer = server.client.get("/api/identification/some-run/cancel")
    assert answer.status_code == 405
    assert answer.headers["allow"] == "POST"
    assert server.client.get("/api/identification/some-run/data.csv").status_code == 404


def test_the_rider_profile_is_typed(server: LiveServer, spec: dict) -> None:
    """Was: any string in the schema, refused by the simulated bike."""
    schema = spec["components"]["schemas"]["SimPatch"]["properties"]["rider_profile"]
    assert {"hold", "sine", "slalom", "torque_chirp"} <= set(schema["enum"])
    answer = server.client.patch("/api/sim", json={"rider_profile": "0"}, headers=server.auth())
    assert answer.status_code == 422


def test_a_parameter_set_needs_its_values_or_a_run_in_the_schema(server: LiveServer, spec: dict) -> None:
    """Was: {"name": …} alone was schema-valid; and C_M = 0 was saved, then failed every analysis with 500."""
    schema = spec["components"]["schemas"]["ParameterSetIn"]
    assert len(schema["anyOf"]) == 2
    assert server.client.post("/api/parameter-sets", json={"name": "only_a_name"}, headers=server.auth()).status_code == 422
    assert schema["properties"]["C_M_nms_per_rad"]["exclusiveMinimum"] == 0.0
    values = {"k_nm_per_rad": 40.0, "J_H_kgm2": 0.5, "C_H_nms_per_rad": 0.5, "f_H_nm": 0.1,
              "J_M_kgm2": 0.01, "C_M_nms_per_rad": 0.0, "f_M_nm": 0.1}
    answer = server.client.post("/api/parameter-sets", json={"name": "undamped_motor", **values}, headers=server.auth())
    assert answer.status_code == 422
    assert server.client.get("/api/parameter-sets/undamped_motor").status_code == 404


def test_a_subnormal_frequency_is_refused(server: LiveServer) -> None:
    """Was: f_min_hz=5e-324 (allowed by gt=0) divided by zero: 500."""
    answer = server.client.get("/api/analysis/frequency-response", params={"f_min_hz": 5e-324})
    assert answer.status_code == 422


if __name__ == "__main__":  # pragma: no cover - `python tests/server/test_openapi_contract.py` runs the fuzz alone
    sys.exit(pytest.main([__file__, "-k", "schemathesis", "-q"]))
