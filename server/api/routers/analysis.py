"""GET /api/analysis/frequency-response, /stability and /robustness: the current configuration,
or the current one with any of the law's fields overridden by query parameters and its model from a
steering parameter set (`parameter_set`, GET /api/parameter-sets) (nothing changes);
and /bicycle: the moving bicycle's eigenvalues against speed, with the assist off or that law closed."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Query
from pydantic import ValidationError

from controller.analysis import PoleReport, closed_loop, frequency_response, pole_report, stability, target_match
from controller.assist import (
    FRICTION_COMPENSATION_RANGE_NM,
    INJECTED_DAMPING_RANGE_NMS_PER_RAD,
    TARGET_DAMPING_RANGE_NMS_PER_RAD,
    TARGET_INERTIA_RANGE_KGM2,
    AssistConfig,
)
from controller.bicycle import (
    FRONT_SEAT_MAX_LOAD_KG,
    SPEED_SEARCH_MAX_M_S,
    BicycleParameterSet,
    bicycle_analysis,
    loaded_bicycle,
    parameter_set,
    toddler_body,
)
from controller.parameter_sets import NAME_PATTERN
from controller.rolling_robustness import rolling_report_dict
from controller.params import SpringType
from controller.qfilter import OMEGA_C_HZ_MAX, OMEGA_C_HZ_MIN, Q_DAMPING
from server.api.bicycle_schemas import BicycleAnalysisOut, CustomBicycleSetIn
from server.api.deps import LoopDep
from server.api.names import SPRINGS, ModeName, SpringName
from server.api.responses import CROSS_FIELD_422, refusals
from server.api.schemas import FrequencyResponseOut, RobustnessOut, StabilityOut
from server.errors import Invalid
from server.api.routers.parameter_sets import OptionalStoreDep
from server.loop.changes import PARAMETER_SET, build_config
from server.loop.verdict import pole_detail

router = APIRouter(prefix="/api/analysis", tags=["analysis"])

Q_LEAD_MAX = max(a1 + a2 for a1, a2 in Q_DAMPING.values())

F_LOWEST_HZ = 1e-4
"""Lowest frequency of a Bode request, Hz (a subnormal one divides by zero in the response)."""


@contextmanager
def _analysable() -> Iterator[None]:
    """An analysis the model cannot be put through (a saved parameter set without damping, …) is
    the request's fault, not the server's: Invalid (422)."""
    try:
        yield
    except (ValueError, ArithmeticError) as exc:
        raise Invalid(f"the model cannot be analysed: {exc}") from None


_ANALYSIS_REFUSALS = refusals(422, c422=CROSS_FIELD_422 + " Also: f_min_hz below f_max_hz; a bicycle set, speeds "
                              "and front load the model takes.")


def _bounded(lo: float, hi: float, unit: str) -> Any:
    return Query(ge=lo, le=hi, allow_inf_nan=False, description=f"{unit} (default: current).")


async def law_query(
    omega_c_hz: Annotated[float | None, _bounded(OMEGA_C_HZ_MIN, OMEGA_C_HZ_MAX, "Q cut-off, Hz")] = None,
    spring: Annotated[SpringName | None, Query(description="Spring set (default: current).")] = None,
    assist_mode: Annotated[ModeName | None, Query(description="Assist law (default: current).")] = None,
    target_inertia_kgm2: Annotated[float | None, _bounded(*TARGET_INERTIA_RANGE_KGM2, "Felt inertia J_T, kg·m²")] = None,
    target_damping_nms_per_rad: Annotated[float | None, _bounded(*TARGET_DAMPING_RANGE_NMS_PER_RAD, "Felt damping C_T, N·m·s/rad")] = None,
    q_lead: Annotated[float | None, _bounded(0.0, Q_LEAD_MAX, "Numerator zero β of Q, dimensionless (at most a1 + a2 of the Q variant)")] = None,
    injected_damping_nms_per_rad: Annotated[float | None, _bounded(*INJECTED_DAMPING_RANGE_NMS_PER_RAD, "Injected damping, N·m·s/rad")] = None,
    friction_compensation_nm: Annotated[float | None, _bounded(*FRICTION_COMPENSATION_RANGE_NM, "Friction compensation, N·m")] = None,
) -> dict[str, Any]:
    """The law's fields given as query parameters, as a change (build_config's keys)."""
    given = {"omega_c_hz": omega_c_hz, "spring": spring, "assist_mode": assist_mode,
             "target_inertia_kgm2": target_inertia_kgm2, "target_damping_nms_per_rad": target_damping_nms_per_rad,
             "q_lead": q_lead, "injected_damping_nms_per_rad": injected_damping_nms_per_rad, "friction_compensation_nm": friction_compensation_nm}
    return {k: v for k, v in given.items() if v is not None}


LawQ = Annotated[dict[str, Any], Depends(law_query)]


async def config_query(loop: LoopDep, changes: LawQ) -> AssistConfig:
    """The configuration to analyse: the running one with the given fields replaced (Invalid → 422)."""
    base, limits = loop.current_configs()
    return build_config(base, limits, changes)[0]


ConfigQ = Annotated[AssistConfig, Depends(config_query)]


async def model_config_query(
    loop: LoopDep,
    changes: LawQ,
    store: OptionalStoreDep,
    steering_set: Annotated[str | None, Query(alias="parameter_set", pattern=NAME_PATTERN.pattern, description=(
        "The controller's model from this parameter set (GET /api/parameter-sets; default: the running model); "
        "a spring given too replaces its k."))] = None,
) -> AssistConfig:
    """`config_query` with the controller's model from a parameter set, not yet running (Invalid → 422)."""
    base, limits = loop.current_configs()
    with_set = {**changes, PARAMETER_SET: steering_set} if steering_set is not None else changes
    return build_config(base, limits, with_set, store.get if store is not None else None)[0]


ModelConfigQ = Annotated[AssistConfig, Depends(model_config_query)]


def _finite(values: list[float]) -> list[float | None]:
    return [v if math.isfinite(v) else None for v in values]


def _identity(cfg: AssistConfig) -> dict[str, Any]:
    return {"omega_c_hz": cfg.omega_c_hz, "spring": cfg.spring, "assist_mode": cfg.mode.value,
            "target_inertia_kgm2": cfg.target_inertia_kgm2, "target_damping_nms_per_rad": cfg.target_damping_nms_per_rad}


def pole_report_dict(report: PoleReport, sample_hz: float | None = None) -> dict[str, Any]:
    """GET /api/analysis/stability body for one loop (`sample_hz` given for the discrete loop)."""
    body: dict[str, Any] = {
        "poles": [[float(r), float(i)] for r, i in report.poles],
        "stable": report.stable,
        "least_stable": pole_detail(report, sample_hz),
        "stability_margin": report.stability_margin,
        "rigid_body_poles": report.rigid_body_poles,
    }
    if sample_hz is not None:
        body["sample_hz"] = sample_hz
        body["max_abs"] = max(math.hypot(r, i) for r, i in report.poles) if report.poles else 0.0
    return body


@router.get(
    "/frequency-response",
    response_model=FrequencyResponseOut,
    summary="Bode data θ_H/T_H: the paper's G_R, the felt target G_T, with mass, the closed loop and the discrete loop as run",
    responses=_ANALYSIS_REFUSALS,
)
def get_frequency_response(
    cfg: ModelConfigQ,
    f_min_hz: Annotated[float, Query(ge=F_LOWEST_HZ, le=1e4, allow_inf_nan=False, description="Hz.")] = 0.01,
    f_max_hz: Annotated[float, Query(ge=F_LOWEST_HZ, le=1e4, allow_inf_nan=False, description="Hz.")] = 100.0,
    n: Annotated[int, Query(ge=2, le=2000, description="Log-spaced points.")] = 200,
) -> dict[str, Any]:
    if not f_min_hz < f_max_hz:
        raise HTTPException(422, f"f_min_hz ({f_min_hz}) must be below f_max_hz ({f_max_hz})")
    f = np.logspace(math.log10(f_min_hz), math.log10(f_max_hz), n)
    with _analysable():
        fr = frequency_response(cfg, f)
        match = target_match(cfg)
    body: dict[str, Any] = {"f_hz": fr["f_hz"]}
    for key in ("ideal", "target", "with_mass", "closed_loop", "closed_loop_discrete"):
        bode = fr[key]
        assert isinstance(bode, dict)
        body[key] = {"mag_db": _finite(bode["mag_db"]), "phase_deg": _finite(bode["phase_deg"])}
    body["target_match"] = dataclasses.asdict(match)
    body.update(_identity(cfg))
    return body


@router.get(
    "/stability",
    response_model=StabilityOut,
    summary="Closed-loop poles: continuous design (s-plane, rad/s) and discrete loop as run (z-plane)",
    responses=_ANALYSIS_REFUSALS,
)
def get_stability(
    cfg: ModelConfigQ,
    contact_stiffness_nm_per_rad: Annotated[
        float, Query(ge=0.0, le=1e4, allow_inf_nan=False, description="Environment stiffness on θ_H, N·m/rad "
                     "(default: the simulated tyre's 40 + the rider's 20).")
    ] = 60.0,
    contact_damping_nms_per_rad: Annotated[
        float, Query(ge=0.0, le=1e3, allow_inf_nan=False, description="Environment damping, N·m·s/rad (the rider's arms).")
    ] = 6.0,
) -> dict[str, Any]:
    with _analysable():
        reports = stability(cfg)
        contact = pole_report(
            closed_loop(cfg, discrete=True, environment=(contact_stiffness_nm_per_rad, contact_damping_nms_per_rad))
        )
    return {
        "continuous": pole_report_dict(reports["continuous"]),
        "discrete": pole_report_dict(reports["discrete"], cfg.sample_hz),
        "against_contact": pole_report_dict(contact, cfg.sample_hz),
        "contact_stiffness_nm_per_rad": contact_stiffness_nm_per_rad,
        "contact_damping_nms_per_rad": contact_damping_nms_per_rad,
        **_identity(cfg),
    }


@router.get(
    "/robustness",
    response_model=RobustnessOut,
    summary="The loop over the bike's envelope (mass, tyre, arms, springs, delay): grid plus worst-case search",
    description="What the stability guard checks (with a coarser search, `search=guard`): stable everywhere, "
    "the worst point, its margin ρ (decay rate against the unassisted loop's; ≤ 0 is unstable), every grid point, "
    "and the free-handlebar loop. The full search takes a fraction of a second.",
    responses=_ANALYSIS_REFUSALS,
)
def get_robustness(
    cfg: ModelConfigQ,
    loop: LoopDep,
    search: Annotated[str, Query(pattern="^(full|guard)$", description="full (default) or guard (the guard's coarser search).")] = "full",
    grid: Annotated[bool, Query(description="Include every grid point.")] = True,
) -> dict[str, Any]:
    with _analysable():
        report = loop.stability.robust(cfg, full=search == "full")
        # for the bicycle law part of the guard's verdict; for the standstill laws only reported
        rolling = loop.stability.cached_call(rolling_report_dict, cfg, grid)
    return {**report.as_dict(with_grid=grid), **_identity(cfg), "search": search, "rolling": rolling}


# --- the moving bicycle (issue 14) ------------------------------------------------------------------

MAX_SPEEDS = 401
"""Most speeds one request may ask for (0…10 m/s every 0.025 m/s)."""
DEFAULT_SPEEDS_M_S = tuple(round(0.1 * i, 10) for i in range(101))
"""0, 0.1, …, 10 m/s."""


def _speeds(text: str | None) -> tuple[float, ...]:
    """The `speeds` query, comma-separated m/s; `Invalid` (422) unless 1…MAX_SPEEDS finite values in 0…15 m/s."""
    if text is None:
        return DEFAULT_SPEEDS_M_S
    parts = [part.strip() for part in text.split(",")]
    if len(parts) > MAX_SPEEDS:
        raise Invalid(f"speeds: at most {MAX_SPEEDS} values, got {len(parts)}")
    values = []
    for part in parts:
        try:
            v = float(part)
        except ValueError:
            raise Invalid(f"speeds: a comma-separated list of numbers in m/s (e.g. 0,0.5,1), got {part!r}") from None
        if not (math.isfinite(v) and 0.0 <= v <= SPEED_SEARCH_MAX_M_S):
            raise Invalid(f"speeds must be within 0…{SPEED_SEARCH_MAX_M_S:g} m/s, got {part!r}")
        values.append(v)
    return tuple(values)


def _bicycle_set(spec: str) -> BicycleParameterSet:
    """A set by name, or the JSON text of a custom set (`CustomBicycleSetIn`); `Invalid` (422) otherwise."""
    if not spec.lstrip().startswith("{"):
        return parameter_set(spec)  # ValueError names the known sets
    try:
        custom = CustomBicycleSetIn.model_validate_json(spec)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(x) for x in e['loc']) or 'parameter_set'}: {e['msg']}" for e in exc.errors())
        raise Invalid(f"parameter_set: not a custom set ({problems})") from None
    return parameter_set(custom.model_dump())


def _front_load(pset: BicycleParameterSet, mass_kg: float) -> dict[str, Any]:
    loaded = loaded_bicycle(pset, mass_kg)  # ValueError: out of range, or a set without a seat
    if mass_kg == 0.0:
        return {"mass_kg": 0.0, "x_m": None, "height_m": None, "steer_axis_inertia_kgm2": 0.0, "front_frame_mass_kg": loaded.mH}
    body = toddler_body(mass_kg, bike=pset.bicycle)
    return {"mass_kg": mass_kg, "x_m": body.x_m, "height_m": -body.z_m,
            "steer_axis_inertia_kgm2": body.steer_axis_inertia(pset.bicycle), "front_frame_mass_kg": loaded.mH}


def _law(cfg: AssistConfig) -> dict[str, Any]:
    return {**_identity(cfg), "q_lead": cfg.q_lead, "injected_damping_nms_per_rad": cfg.injected_damping_nms_per_rad,
            "friction_compensation_nm": cfg.friction_compensation_nm, "sample_hz": cfg.sample_hz,
            "model_inertia_kgm2": cfg.plant.loaded.inertia_kgm2, "loop": "discrete as run"}


@router.get(
    "/bicycle",
    response_model=BicycleAnalysisOut,
    summary="The moving bicycle: eigenvalues against speed, weave and capsize speeds, the self-stable band",
    description="The linearised Whipple–Carvallo bicycle (Meijaard et al. 2007, M q̈ + v C1 q̇ + (g K0 + v² K2) q = f) "
    "of a parameter set with a toddler of `front_load_kg` lumped into the front frame (controller.bicycle).\n\n"
    "- `parameter_set=benchmark` is exactly the 2-DOF benchmark bicycle (4 eigenvalues a speed, Table 2 of the paper); "
    "it has no seat and no drive (front_load_kg must be 0, assist must be off).\n"
    "- `parameter_set=toddler_ebike`: the bike with the paper's spring and motor on the steering axis "
    "(6 eigenvalues a speed with assist=off: the motor turns freely behind the spring).\n"
    "- **Custom sets**: `parameter_set` may be the JSON text (URL-encoded) of "
    '`{"bicycle": {the 25 Table 1 parameters}, "has_front_seat": true, "has_steer_drive": true}`; '
    "the `parameter_set` of any answer is a template. A GET keeps the analysis a read: it changes nothing, "
    "needs no token and is not a write in the audit log.\n"
    "- `assist=on`: the linearised closed loop of bicycle, spring, motor and the assist law, the running "
    "configuration with any of the law's query fields (as /stability) overriding it, discrete as run at the "
    "controller's rate (poles reported as s = ln z / T). A law that only scales the torque sensor (`proportional`) "
    "does not move the eigenvalues: it scales the rider's input, which is not in the state matrix. The drive's "
    "spring is the configuration's in both cases.\n\n"
    "Speeds: at most 401, each within 0…15 m/s (also the search range of the characteristic speeds). "
    "The computation (≈ 0.03–0.3 s) runs in the stability guard's worker process and is cached.",
    responses=_ANALYSIS_REFUSALS,
)
def get_bicycle(
    cfg: ConfigQ,
    loop: LoopDep,
    parameter_set_: Annotated[str, Query(alias="parameter_set", max_length=4000,
                                         description='"benchmark", "toddler_ebike", or a custom set as JSON text.')] = "toddler_ebike",
    front_load_kg: Annotated[float, Query(ge=0.0, le=40.0, allow_inf_nan=False, description=(
        f"Toddler on the front seat, kg (the seat class ends at {FRONT_SEAT_MAX_LOAD_KG:g} kg; up to 40 is extrapolation)."))] = 0.0,
    speeds: Annotated[str | None, Query(max_length=10_000, description="Comma-separated speeds, m/s (default 0, 0.1, …, 10).")] = None,
    assist: Annotated[Literal["on", "off"], Query(description="off: the bike alone; on: closed around the assist law.")] = "off",
) -> dict[str, Any]:
    speeds_m_s = _speeds(speeds)
    try:
        pset = _bicycle_set(parameter_set_)
        load = _front_load(pset, front_load_kg)
        if assist == "on" and not pset.has_steer_drive:
            raise ValueError(f"parameter set {pset.name!r} has no steering drive: assist must be off")
        if pset.has_steer_drive and cfg.spring not in SPRINGS:
            raise ValueError(f"the configuration's spring is custom (k = {cfg.plant.spring_stiffness_nm_per_rad:g} N·m/rad); "
                             f"the bicycle's drive knows springs {list(SPRINGS)}: pass spring=")
        spring = cfg.spring if pset.has_steer_drive else SpringType.B.value
        law = cfg if assist == "on" else None
        result = loop.stability.cached_call(bicycle_analysis, pset, front_load_kg, speeds_m_s, law, True, spring)
    except ValueError as exc:
        raise Invalid(str(exc)) from None
    eig = result["eigenvalues"]
    return {
        **{k: result[k] for k in ("speeds_m_s", "weave_speed_m_s", "capsize_speed_m_s", "self_stable_range_m_s", "search_max_m_s")},
        "eigenvalues": [[_finite(pair) for pair in row] for row in eig.tolist()],
        "modes": int(eig.shape[1]),
        "model": _model_words(pset, law),
        "assist": assist,
        "spring": spring if pset.has_steer_drive else None,
        "law": _law(law) if law is not None else None,
        "parameter_set": {"name": pset.name, "description": pset.description, "has_front_seat": pset.has_front_seat,
                          "has_steer_drive": pset.has_steer_drive, "bicycle": pset.bicycle.as_dict()},
        "front_load": load,
    }


def _model_words(pset: BicycleParameterSet, law: AssistConfig | None) -> str:
    if not pset.has_steer_drive:
        return "the 2-DOF Whipple–Carvallo bicycle (roll, steer)"
    if law is None:
        return "bicycle + spring + motor (motor free, no assist)"
    return f"bicycle + spring + motor + the {law.mode.value} law's controller, discrete as run at {law.sample_hz:g} Hz"
