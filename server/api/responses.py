"""The OpenAPI `responses` of the routes: every refusal a route can answer, with the one error body
(`RefusedOut`), and the `Allow` header of a 405.

- `refusals(404, 409, …)`: the `responses=` of a route for the codes only its own code gives
  (no such run, not ended yet, …), each with `RefusedOut` and a default description.
- `document_refusals(app)`: after the routers are included, adds to every route the codes that
  the shared machinery gives it, read from the route itself: 403 (the Host/Origin guard, every
  route), 401 and 429 (the write token, `require_write_token`), 503 (a service not running: the
  loop, the experiment engine, …), 404 (the capture buffer disabled), 422 (any parameter or body:
  validation), 400 (a body that cannot be parsed at all, e.g. not UTF-8).

The `Allow` of a 405 is server/api/errors.py's (`allow_header`).
"""

from __future__ import annotations

from typing import Any
from collections.abc import Iterable, Iterator

from fastapi import FastAPI
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from fastapi.utils import create_model_field

from server.api import deps
from server.api.routers.parameter_sets import get_parameter_store
from server.api.schemas import RefusedOut
from server.experiments.registry import MAX_UNFINISHED

REASONS: dict[int, str] = {
    400: "The body could not be parsed (not UTF-8, or not readable as JSON).",
    401: "A write without the valid token (`Authorization: Bearer`), when writes need one.",
    403: "A foreign Host, or a write from a foreign Origin/Referer (server/api/middleware.py).",
    404: "Not found here (no such run, set or file; no simulated bike).",
    409: "Valid, but not now, or refused by the stability guard (the body names the least-stable pole).",
    422: "Invalid: wrong type, out of range, unknown name or field (nothing changed).",
    429: "Too many wrong tokens from this client: answered late (Retry-After).",
    503: "A service is not running or did not answer in time (retry; nothing changed).",
}
"""The default description of each refusal."""

CROSS_FIELD_422 = ("Invalid, also where a schema cannot say it: a rule between fields or against the state in force "
                   "(q_lead at most a1 + a2 of the Q variant in force, a parameter_set that exists, sample_hz equal to "
                   "the running rate, …). Nothing changed.")
"""The 422 of a route whose validation goes beyond its schema (the body names the rule)."""

_SERVICES_503 = (deps.get_loop, deps.get_experiments, deps.get_sweeps, deps.get_identification, get_parameter_store)
_SERVICES_404 = (deps.get_captures,)


def refusals(*codes: int, **descriptions: str) -> dict[int | str, dict[str, Any]]:
    """`responses=` for `codes`, each with the error body `RefusedOut`; `descriptions` (by "c409"…)
    replace the default description of a code."""
    return {code: {"model": RefusedOut, "description": descriptions.get(f"c{code}", REASONS[code])} for code in codes}


def _calls(dependant: Dependant) -> Iterable[Any]:
    for sub in dependant.dependencies:
        if sub.call is not None:
            yield sub.call
        yield from _calls(sub)


def _has_params(dependant: Dependant) -> bool:
    if dependant.path_params or dependant.query_params or dependant.header_params or dependant.cookie_params or dependant.body_params:
        return True
    return any(_has_params(sub) for sub in dependant.dependencies)


def implied_codes(route: APIRoute) -> set[int]:
    """The refusals the shared machinery can give `route` (module docstring)."""
    calls = set(_calls(route.dependant))
    codes = {403}
    if deps.require_write_token in calls:
        codes |= {401, 429}
    if calls.intersection(_SERVICES_503):
        codes.add(503)
    if calls.intersection(_SERVICES_404):
        codes.add(404)
    if _has_params(route.dependant):
        codes.add(422)
    if route.body_field is not None:
        codes.add(400)
    return codes


def api_routes(routes: Iterable[Any]) -> Iterator[Any]:
    """Every route of `routes`, those of included routers too (FastAPI ≥ 0.16x keeps an included
    router as one entry; the project includes routers without a prefix of their own)."""
    for route in routes:
        included = getattr(route, "original_router", None)
        if included is not None:
            yield from api_routes(included.routes)
        else:
            yield route


def document_refusals(app: FastAPI) -> None:
    """Add every implied refusal to the `responses` of each API route (before the schema is first built)."""
    for route in api_routes(app.router.routes):
        if not isinstance(route, APIRoute) or not route.include_in_schema:
            continue
        for code, entry in refusals(*sorted(implied_codes(route))).items():
            if code in route.responses or str(code) in route.responses:
                continue
            route.responses[code] = entry
            route.response_fields[code] = create_model_field(
                name=f"Response_{code}_{route.unique_id}", type_=RefusedOut, mode="serialization")


RUN_LIMIT_503 = (f"Refused, nothing started: {MAX_UNFINISHED} runs of this kind are unfinished (queued, running or "
                 "analysing); retry when one has ended or is cancelled (Retry-After). Also: a service is not running.")
"""The 503 of a long run's start (server/experiments/registry.py MAX_UNFINISHED)."""

