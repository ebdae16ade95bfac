"""GET /api/analysis/bicycle on a real server (uvicorn on loopback, the loop and the guard's worker as
processes of their own), against Meijaard et al. (2007)'s published benchmark and independent
computations with controller.bicycle called directly."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from controller import bicycle as b
from controller.assist import AssistMode, controller_state_space
from controller.params import TABLE_I_IDEAL, TABLE_I_LOADED
from tests.controller.test_bicycle import PUBLISHED_CAPSIZE_SPEED, PUBLISHED_WEAVE_SPEED, published_eigenvalues
from tests.server.conftest import LiveServer

PATH = "/api/analysis/bicycle"


def analysis(server: LiveServer, **params: Any) -> dict[str, Any]:
    r = server.client.get(PATH, params=params, timeout=60.0)
    assert r.status_code == 200, r.text
    return r.json()


def as_complex(rows: list[list[list[float]]]) -> list[np.ndarray]:
    return [np.array([complex(re, im) for re, im in row]) for row in rows]


def assert_same_eigenvalues(got: np.ndarray, expected: np.ndarray, tol: float) -> None:
    """Equal as multisets (repeated roots paired by an optimal assignment), within `tol` relative to max(1, |λ|)."""
    assert got.shape == expected.shape
    rows, cols = linear_sum_assignment(np.abs(got[:, None] - expected[None, :]))
    error = np.abs(got[rows] - expected[cols]) / np.maximum(1.0, np.abs(expected[cols]))
    assert error.max() <= tol, (got[rows], expected[cols])


# --- the published benchmark ---------------------------------------------------------------------------


def test_the_benchmark_is_the_two_dof_bicycle_of_table_2(sim_server: LiveServer) -> None:
    body = analysis(sim_server, parameter_set="benchmark", speeds=",".join(str(v) for v in range(11)))
    assert body["speeds_m_s"] == [float(v) for v in range(11)]
    assert body["modes"] == 4 and [len(row) for row in body["eigenvalues"]] == [4] * 11
    for v, got in enumerate(as_complex(body["eigenvalues"])):
        # Table 2 prints 14 decimals; 13 significant digits is what it and a double eigen-solve agree to
        # (tests/controller/test_bicycle.py explains the one entry at 7 m/s printed 6e-13 off)
        expected = published_eigenvalues(v)
        assert np.all(np.abs(np.sort_complex(got) - expected) <= 1e-13 * np.maximum(1.0, np.abs(expected)))
    assert body["weave_speed_m_s"] == pytest.approx(PUBLISHED_WEAVE_SPEED, abs=5e-14)
    assert body["capsize_speed_m_s"] == pytest.approx(PUBLISHED_CAPSIZE_SPEED, abs=5e-14)
    assert body["self_stable_range_m_s"] == pytest.approx([PUBLISHED_WEAVE_SPEED, PUBLISHED_CAPSIZE_SPEED], abs=5e-14)
    # to the precision the paper prints its speeds in the abstract: 4.292 and 6.024 m/s
    assert round(body["weave_speed_m_s"], 3) == 4.292 and round(body["capsize_speed_m_s"], 3) == 6.024
    assert body["assist"] == "off" and body["law"] is None and body["spring"] is None
    assert body["parameter_set"]["name"] == "benchmark" and "Meijaard" in body["parameter_set"]["description"]
    assert body["parameter_set"]["bicycle"] == b.BENCHMARK.as_dict()


def test_the_benchmark_sent_as_a_custom_json_set_gives_the_same_answer(sim_server: LiveServer) -> None:
    custom = {"bicycle": b.BENCHMARK.as_dict(), "has_front_seat": False, "has_steer_drive": False}
    by_name = analysis(sim_server, parameter_set="benchmark", speeds="0.5,4.5,9")
    by_json = analysis(sim_server, parameter_set=json.dumps(custom), speeds="0.5,4.5,9")
    assert by_json["parameter_set"]["name"] == "custom"
    assert by_json["eigenvalues"] == by_name["eigenvalues"]
    assert by_json["self_stable_range_m_s"] == by_name["self_stable_range_m_s"]


# --- the front-seat load ---------------------------------------------------------------------------------


def test_the_front_load_moves_the_eigenvalues_as_the_lumped_bicycle_says(sim_server: LiveServer) -> None:
    """Through the API (toddler_ebike, 12 kg, the drive's spring B) against controller.bicycle called
    directly: the toddler lumped into the front frame by hand, the drive built for that load."""
    speeds = [0.5, 2.0, 4.0, 8.0]
    body = analysis(sim_server, parameter_set="toddler_ebike", front_load_kg=12.0, speeds=",".join(map(str, speeds)), spring="B")
    empty = analysis(sim_server, parameter_set="toddler_ebike", front_load_kg=0.0, speeds=",".join(map(str, speeds)), spring="B")
    lumped = b.canonical(b.lump_into_front_frame(b.TODDLER_EBIKE, b.toddler_body(12.0, bike=b.TODDLER_EBIKE)))
    drive = b.steer_drive(12.0, "B")
    assert body["modes"] == 6 and body["spring"] == "B"
    for v, got, unloaded in zip(speeds, as_complex(body["eigenvalues"]), as_complex(empty["eigenvalues"])):
        expected = np.linalg.eigvals(b.coupled_state_space(lumped, drive, v)[0])
        assert_same_eigenvalues(got, expected, 1e-9)
        assert np.abs(np.sort_complex(got) - np.sort_complex(unloaded)).max() > 0.05
    load = body["front_load"]
    assert load["mass_kg"] == 12.0 and load["front_frame_mass_kg"] == pytest.approx(b.TODDLER_EBIKE.mH + 12.0)


def test_ten_kilograms_add_table_is_load_inertia_about_the_steering_axis(sim_server: LiveServer) -> None:
    """The paper's 10 kg test mass adds J_H − J_R of its Table I about the steering axis."""
    load = analysis(sim_server, parameter_set="toddler_ebike", front_load_kg=10.0, speeds="1")["front_load"]
    assert load["steer_axis_inertia_kgm2"] == pytest.approx(TABLE_I_LOADED.inertia_kgm2 - TABLE_I_IDEAL.inertia_kgm2, rel=1e-9)


def test_a_custom_lumped_set_without_drive_is_the_two_dof_bicycle_of_it(sim_server: LiveServer) -> None:
    lumped = b.lump_into_front_frame(b.TODDLER_EBIKE, b.toddler_body(8.0, bike=b.TODDLER_EBIKE))
    custom = json.dumps({"bicycle": lumped.as_dict(), "has_front_seat": False, "has_steer_drive": False})
    body = analysis(sim_server, parameter_set=custom, speeds="1,3,5")
    can = b.canonical(lumped)
    assert body["modes"] == 4
    for v, got in zip((1.0, 3.0, 5.0), as_complex(body["eigenvalues"])):
        assert_same_eigenvalues(got, np.linalg.eigvals(b.whipple_state_space(can, v)[0]), 1e-12)


# --- the assist closed around the bike ------------------------------------------------------------------


def test_assist_on_closes_the_running_law_around_bicycle_spring_and_motor(sim_server: LiveServer) -> None:
    running = sim_server.loop.current_configs()[0]
    assert running.mode is AssistMode.DOB  # tests/server/conftest.test_settings
    speeds = [1.0, 3.0, 6.0]
    q = {"parameter_set": "toddler_ebike", "front_load_kg": 10.0, "speeds": "1,3,6"}
    off = analysis(sim_server, **q, assist="off")
    on = analysis(sim_server, **q, assist="on")
    n_controller = controller_state_space(running)[0].shape[0]
    assert off["modes"] == 6 and on["modes"] == 6 + n_controller  # more eigenvalues: the controller's states
    assert on["law"]["assist_mode"] == "dob" and on["law"]["omega_c_hz"] == running.omega_c_hz
    assert on["law"]["target_inertia_kgm2"] == running.target_inertia_kgm2
    direct = b.bicycle_model(b.parameter_set("toddler_ebike"), 10.0, running, discrete=True, spring=running.spring)
    for v, got in zip(speeds, as_complex(on["eigenvalues"])):
        assert_same_eigenvalues(got, direct.eigenvalues(v), 1e-9)
    # the law off inside the same closed loop: the bike's own modes (assist=off) plus the controller's filters
    law_off = analysis(sim_server, **q, assist="on", assist_mode="off")
    for got_law_off, got_off, got_on in zip(*(as_complex(x["eigenvalues"]) for x in (law_off, off, on))):
        rows, cols = linear_sum_assignment(np.abs(got_off[:, None] - got_law_off[None, :]))
        assert (np.abs(got_off[rows] - got_law_off[cols]) / np.maximum(1.0, np.abs(got_off[rows]))).max() < 1e-8
        assert np.abs(np.sort_complex(got_on) - np.sort_complex(got_law_off)).max() > 1e-6  # the DOB does act


def test_the_papers_dob_moves_the_bicycle_modes_and_the_query_overrides_the_running_law(sim_server: LiveServer) -> None:
    running = sim_server.loop.current_configs()[0]
    paper = {"omega_c_hz": 8.0, "target_inertia_kgm2": TABLE_I_IDEAL.inertia_kgm2,
             "target_damping_nms_per_rad": TABLE_I_IDEAL.viscous_nms_per_rad}
    q = {"parameter_set": "toddler_ebike", "front_load_kg": 10.0, "speeds": "3"}
    on = analysis(sim_server, **q, assist="on", **paper)
    off = analysis(sim_server, **q, assist="off")
    assert on["law"]["omega_c_hz"] == 8.0 and on["law"]["target_inertia_kgm2"] == TABLE_I_IDEAL.inertia_kgm2
    cfg = replace(running, **paper)
    expected = b.bicycle_model(b.parameter_set("toddler_ebike"), 10.0, cfg, discrete=True, spring=cfg.spring).eigenvalues(3.0)
    assert_same_eigenvalues(as_complex(on["eigenvalues"])[0], expected, 1e-9)
    lead_on = max(e[0] for e in on["eigenvalues"][0])
    lead_off = max(e[0] for e in off["eigenvalues"][0])
    assert abs(lead_on - lead_off) > 0.05
    assert sim_server.loop.current_configs()[0] == running  # an analysis changes nothing


def test_every_tuning_field_of_the_query_reaches_the_law(sim_server: LiveServer) -> None:
    """The law's fields the analysis endpoints take (config_query), q_lead among them, as the law analysed."""
    running = sim_server.loop.current_configs()[0]
    fields = {"q_lead": 0.5, "injected_damping_nms_per_rad": 0.1, "target_damping_nms_per_rad": 0.4, "omega_c_hz": 4.0}
    body = analysis(sim_server, parameter_set="toddler_ebike", front_load_kg=5.0, speeds="2", assist="on", **fields)
    assert {k: body["law"][k] for k in fields} == fields
    cfg = replace(running, **fields)
    expected = b.bicycle_model(b.parameter_set("toddler_ebike"), 5.0, cfg, discrete=True, spring=cfg.spring).eigenvalues(2.0)
    assert_same_eigenvalues(as_complex(body["eigenvalues"])[0], expected, 1e-9)


def test_identical_questions_are_answered_from_the_guard_workers_cache(sim_server: LiveServer) -> None:
    guard = sim_server.loop.stability
    q = {"parameter_set": "toddler_ebike", "front_load_kg": 3.5, "speeds": "0,2.5,5", "assist": "on"}
    first = analysis(sim_server, **q)
    computed, hits = guard.computed, guard.hits
    again = analysis(sim_server, **q)
    assert again == first
    assert guard.computed == computed and guard.hits == hits + 1


# --- validation ----------------------------------------------------------------------------------------------

_NAN_SET = json.dumps({"bicycle": {**b.BENCHMARK.as_dict(), "mB": "NaN"}})


@pytest.mark.parametrize(
    ("params", "says"),
    [
        ({"speeds": "nan"}, "speeds"),
        ({"speeds": "1,inf"}, "speeds"),
        ({"speeds": "-0.5"}, "0…15"),
        ({"speeds": "15.01"}, "0…15"),
        ({"speeds": "fast"}, "numbers"),
        ({"speeds": "1,,2"}, "numbers"),
        ({"speeds": ""}, "numbers"),
        ({"speeds": ",".join(["1"] * 402)}, "at most 401"),
        ({"parameter_set": "tandem"}, "unknown parameter set"),
        ({"parameter_set": "{not json"}, "not a custom set"),
        ({"parameter_set": json.dumps({"bicycle": {"w": 1.0}})}, "missing"),
        ({"parameter_set": json.dumps({"bicycle": b.BENCHMARK.as_dict(), "wheels": 3})}, "not a custom set"),
        ({"parameter_set": _NAN_SET}, "not a custom set"),
        ({"parameter_set": json.dumps({"bicycle": {**b.BENCHMARK.as_dict(), "mB": -1.0}})}, "positive"),
        ({"parameter_set": "benchmark", "front_load_kg": 5}, "no front seat"),
        ({"parameter_set": "benchmark", "assist": "on"}, "no steering drive"),
        ({"front_load_kg": -1}, "front_load_kg"),
        ({"front_load_kg": 41}, "front_load_kg"),
        ({"front_load_kg": "nan"}, "front_load_kg"),
        ({"assist": "maybe"}, "assist"),
        ({"assist": "on", "omega_c_hz": 1e6}, "omega_c_hz"),
    ],
)
def test_bad_input_is_a_422_that_says_what_is_wrong(sim_server: LiveServer, params: dict[str, Any], says: str) -> None:
    r = sim_server.client.get(PATH, params=params)
    assert r.status_code == 422, r.text
    assert says in r.text


def test_the_largest_request_is_served(sim_server: LiveServer) -> None:
    speeds = [round(0.0375 * i, 6) for i in range(401)]
    body = analysis(sim_server, parameter_set="benchmark", speeds=",".join(map(str, speeds)))
    assert body["speeds_m_s"] == speeds and len(body["eigenvalues"]) == 401
    assert all(math.isfinite(x) for row in body["eigenvalues"] for pair in row for x in pair)
