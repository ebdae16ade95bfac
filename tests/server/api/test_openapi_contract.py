"""The OpenAPI document is exact (issue 25 item 5): schemathesis with every check against a real
server finds nothing, within a time budget; and one regression test per kind of mismatch it found
(undocumented status codes, requests the schema allows but the validation refuses, `Allow` on
405, responses that violated their schema).

The fuzz (`test_schemathesis_finds_nothing`) runs the schemathesis CLI (`-c all`: every phase,
every check) against this module's server, with the token, on every operation. The starts of long
runs — POST /api/experiments, /api/sweeps, /api/identification — are fuzzed too: each accepted one
is a batch run in the worker processes for up to minutes, so the fuzz does what a user who only
wanted to see a run start does, it cancels it (a hook: every 202 with a Location is followed by
POST <Location>/cancel, which ends the run at once; the job a worker is in the middle of finishes
there). The server is the product's: at most `server.experiments.registry.MAX_UNFINISHED` unfinished runs of a kind
(503 with Retry-After beyond, documented), one simulation worker (so the jobs left by cancelled
runs keep one core free for the server and schemathesis).

Configured, and why:

- the failed-token throttle answers the 4th wrong token of a client with 429 after a delay (by
  design, README "Access"; documented on every write): schemathesis' `ignored_auth` check sends
  many wrong tokens and expects 401/403, so this server's throttle counts none as beyond the free
  ones (tests/server/api/test_auth.py tests the throttle).
- POST /api/experiments: the coverage phase sends its negative cases only (every constraint broken:
  each must be refused); its positive cases come from the fuzzing phase. The coverage phase's
  positive cases are every boundary value of every field, ≈ 770 accepted or cross-field-refused
  starts, and each new controller configuration among them is a stability-guard analysis
  (0.1–2 s): minutes. The same sub-schemas are fuzzed with their positive coverage where they are
  cheap — the simulated bike's knobs and rider parameters in PATCH /api/sim, the law fields in
  PATCH /api/config, a condition as a sweep's base (POST /api/sweeps) — and
  tests/server/experiments/test_experiments.py sends schema-valid boundary requests.
- the stateful phase follows the schema's own links only (none are declared): links inferred
  from the Location of a started run lead to its downloads, which a run cancelled before its first
  condition ended does not have (404, documented).
- a 422 is an accepted answer to a schema-valid request only where the validation goes beyond
  what a schema can say, documented on those routes (`CROSS_FIELD_422`): rules between fields or
  against the state in force (q_lead against the Q variant in force, a parameter_set that exists,
  sample_hz equal to the running rate, the slalom rider's speed) — GET /api/analysis/*,
  PATCH /api/config, PATCH /api/sim, POST /api/parameter-sets (`from_identification` of a run),
  POST /api/experiments and /api/sweeps (a condition's law against the configuration in force, its
  simulated bike's knobs between them, a sweep's number of points). POST /api/identification is
  not among them: its schema is its validation.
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
FUZZ_BUDGET_S = 90.0
"""Wall-clock budget of the fuzz on the 2-vCPU machine, s: MAX_EXAMPLES and the long-run configuration
below keep it within (2026-12-24, all 48 operations, ≈ 4 600 requests: 39 s with the machine also
loaded by other work, load average ≈ 4; the 45 operations before took ≈ 25 s quiet, 72 s at load ≈ 9)."""
MAX_EXAMPLES = 10
"""Examples per operation in the fuzzing phase (the coverage phase adds its boundary cases)."""
LONG_RUNS = r"^/api/(experiments|sweeps|identification)$"
"""The paths whose POST starts a long run (the hook cancels each one accepted)."""
CROSS_FIELD_422 = r"^/api/(analysis/.*|config|sim|parameter-sets|experiments|sweeps)$"

HOOKS = f"""
import re

import httpx
import schemathesis

LONG_RUNS = re.compile({LONG_RUNS!r})
TOKEN = {TOKEN!r}


@schemathesis.hook
def after_call(context, case, response):
    # A started run is cancelled at once (module docstring): the user's POST <Location>/cancel.
    if case.method.upper() != "POST" or not LONG_RUNS.match(case.path) or response.status_code != 202:
        return
    location = response.headers.get("location", [None])[0]
    assert location, "a 202 without a Location"
    base = str(response.request.url).split("/api/")[0]
    answer = httpx.post(base + location + "/cancel", headers={{"Authorization": "Bearer " + TOKEN}}, timeout=60.0)
    assert answer.status_code == 200, (location, answer.status_code, answer.text)
    assert answer.json()["status"] in ("cancelled", "done", "failed"), answer.text
"""

CONFIG = f"""
[[operations]]
include-path-regex = "{CROSS_FIELD_422}"
checks.positive_data_acceptance.expected-statuses = ["2xx", "3xx", "401", "403", "404", "409", "422", "429", "5xx"]

[[operations]]
include-name = "POST /api/experiments"
phases.coverage.generation.mode = "negative"

[phases.stateful]
inference.algorithms = []
"""


@pytest.fixture(scope="module")
def server() -> Iterator[LiveServer]:
    live, stop = start_server(test_settings(token=TOKEN, sim_workers=1), tcp_nodelay=True)  # ≈ 1 700 requests: no 40 ms each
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


@pytest.mark.slow
def test_schemathesis_finds_nothing(server: LiveServer, tmp_path: Path) -> None:
    config = tmp_path / "schemathesis.toml"
    config.write_text(CONFIG)
    (tmp_path / "cancel_started_runs.py").write_text(HOOKS)
    cmd = [*_schemathesis(), "--config-file", str(config), "run", f"{server.url}/openapi.json",
           "-c", "all", "-H", f"Authorization: Bearer {TOKEN}",
           "--max-examples", str(MAX_EXAMPLES), "--seed", "25",
           "--workers", "1",  # CPython 3.11's ast.parse is not thread-safe: hypothesis' lambda descriptions race
           "--suppress-health-check", "filter_too_much",  # GET /api/captures/{name:path}: few names are paths
           "--continue-on-failure", "--no-color", "--report-dir", str(tmp_path / "report")]
    # Bounded by MAX_EXAMPLES and CONFIG (≈ 40 s of FUZZ_BUDGET_S on the 2-vCPU machine); no timing is asserted
    # (README "Tests"), the timeout only stops a hung run.
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=4 * FUZZ_BUDGET_S,
                            env={**os.environ, "SCHEMATHESIS_TELEMETRY": "false", "SCHEMATHESIS_HOOKS": "cancel_started_runs",
                                 "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])},
                            cwd=tmp_path)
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


def test_the_sim_knob_table_is_the_simulated_bikes() -> None:
    """The typed knobs (server/api/sim_schemas.py) are every knob hwio.sim takes, each bound as its
    dataclass checks it: the bound is accepted, just beyond it refused (drift between the two fails here)."""
    import math

    from hwio.sim import KNOB_NAMES, SimConfig, apply_knobs
    from server.api.sim_schemas import KNOBS

    assert set(KNOBS) == set(KNOB_NAMES) - {"rider_profile", "rider_params"}
    base = SimConfig()
    for name, knob in KNOBS.items():
        for bound, side in ((knob.low, -1.0), (knob.high, 1.0)):
            if bound is None:
                continue
            step = 1 if knob.kind == "int" else max(1e-9, abs(bound) * 1e-9)
            inside, outside = (bound, bound + side * step) if not (side < 0 and knob.low_open) else (bound + step, bound)
            if knob.kind == "int":
                inside, outside = int(inside), int(outside)
            apply_knobs(base, {name: inside})  # accepted
            if math.isfinite(outside) and name != "seed":  # any int seeds the noise (mod 2⁶⁴): the schema keeps 0…2⁶⁴−1
                with pytest.raises(ValueError):
                    apply_knobs(base, {name: outside})


def test_the_rider_parameter_table_is_the_profiles() -> None:
    """Each profile's parameters and ranges (sim_schemas.RIDER_PARAMS) are what hwio.rider's factories take."""
    import inspect

    from hwio.rider import BALANCE_PROFILES, PROFILES, TORQUE_PROFILES, make_profile
    from server.api.sim_schemas import RIDER_PARAMS

    factories = {**PROFILES, **TORQUE_PROFILES}
    assert set(RIDER_PARAMS) == set(factories) | set(BALANCE_PROFILES)
    for profile, params in RIDER_PARAMS.items():
        target = factories.get(profile) or BALANCE_PROFILES[profile]
        assert set(params) == set(inspect.signature(target).parameters), profile
        if profile in ("recorded", "slalom", "torque_chirp"):
            continue  # a file; rules between the parameters (ChirpIn's and the slalom tests cover them)
        for name, knob in params.items():
            for bound, side in ((knob.low, -1.0), (knob.high, 1.0)):
                make_profile(profile, {name: bound})
                with pytest.raises(ValueError):
                    make_profile(profile, {name: bound + side * 1e-6})


def test_patch_sim_knobs_are_typed(server: LiveServer, spec: dict) -> None:
    """Was: any other knob allowed by the schema (extra="allow"), then refused or a 500 (`"ground": 5`)."""
    schema = spec["components"]["schemas"]["SimPatch"]
    assert schema["additionalProperties"] is False
    assert schema["properties"]["speed_m_s"]["maximum"] == 15.0
    assert "ground" in schema["properties"] and "sample_hz" not in schema["properties"]
    for bad in ({"ground": 5}, {"warp_drive": 1}, {"transport_delay_samples": True}, {"rider_profile": "sine", "rider_params": {"f0_hz": 1.0}}):
        answer = server.client.patch("/api/sim", json=bad, headers=server.auth())
        assert answer.status_code == 422, (bad, answer.text)
    before = server.client.get("/api/sim").json()
    try:
        answer = server.client.patch("/api/sim", json={"torque_noise_nm": 0.03, "sensors": {"encoder_counts_per_rev": 20000.0},
                                                       "ground": {"trail_m": 0.05}}, headers=server.auth())
        assert answer.status_code == 200, answer.text
        assert answer.json()["sensors"]["torque_noise_nm"] == 0.03 and answer.json()["sensors"]["encoder_counts_per_rev"] == 20000
        assert answer.json()["ground"]["trail_m"] == 0.05
    finally:
        server.client.patch("/api/sim", json={"sensors": before["sensors"] | {"seed": before["sensors"]["seed"]},
                                              "ground": before["ground"]}, headers=server.auth())


if __name__ == "__main__":  # pragma: no cover - `python tests/server/api/test_openapi_contract.py` runs the fuzz alone
    sys.exit(pytest.main([__file__, "-k", "schemathesis", "-q"]))
