"""Identification of spring, motor side and handlebar side on the simulated bike and over CAN.

Every run drives `hwio.sim.SimBike` tick by tick as the experiment engine will (read → torque of
the protocol through the server's default limiter → write), with the default sensor model on
(10 000-count encoders, torque-sensor noise), at masses and springs other than the paper's
10 kg / spring B, and compares with the sim's own `true_parameters()`.

What varies between seeded repetitions: the angle the rig starts at (uniform ±0.5 rad, so the
encoder grid falls differently on the motion) and the sensor seed. The coverage study behind the
numbers below (`_coverage_study`, run once, not part of the suite): 30 seeded repetitions of the
full sequence for each of the three cases, seeds 4000–4029 (held out: the interval rule was chosen
on seeds 3000–3019), 630 intervals in all:

    case              worst |error|: J_H, J_M, C_H, C_M, f_H, f_M          truth inside its 95 % interval
    6 kg, spring A    0.06 %, 0.23 %, 1.1 %, 7.8 %, 0.7 %, 0.7 %        205/210 (J_M 27/30, C_M 28/30)
    14 kg, spring B   0.15 %, 0.20 %, 3.6 %, 10.7 %, 0.9 %, 1.3 %       210/210
    6 kg, k = 25      0.08 %, 0.18 %, 0.7 %, 9.4 %, 0.4 %, 1.2 %        210/210
    k: worst error 0.004 %, 90/90 covered

so 625/630 = 99.2 % covered (the intervals over-cover a little; without the quantisation term,
the sandwich intervals alone covered 89 %).
"""

from __future__ import annotations

import math
import uuid
from typing import Any
from collections.abc import Callable, Iterator, Mapping

import can
import numpy as np
import pytest

from controller.analysis import discrete_closed_loop_response, matching_band_hz
from controller.assist import AssistConfig
from controller.identification import (
    PARAMETER_NAMES,
    Estimate,
    FitResult,
    Recording,
    combine,
    fit_handlebar,
    fit_motor,
    fit_spring,
    motor_to_handlebar_response,
)
from controller.identification_protocols import (
    FREE_SIM_KNOBS,
    HandlebarProtocol,
    IdentificationProtocol,
    Limits,
    MotorProtocol,
    SpringProtocol,
    default_protocol,
)
from controller.limiter import LimiterConfig, TorqueLimiter
from controller.parameter_sets import BUILTIN, TABLE_I, from_identification
from controller.params import TABLE_I_IDEAL, TABLE_I_LOADED, AxisParams, PlantParams
from hwio.can_backend import CanBike
from hwio.emulator import BikeEmulator
from hwio.sim import SimBike

TOLERANCE = {  # the issue's accuracy bars, relative
    "k_nm_per_rad": 0.03,
    "J_H_kgm2": 0.05,
    "J_M_kgm2": 0.10,
    "C_H_nms_per_rad": 0.25,
    "C_M_nms_per_rad": 0.25,
    "f_H_nm": 0.25,
    "f_M_nm": 0.25,
}
CASES = {  # (front-seat mass kg, spring set, custom k N·m/rad or None)
    "6kg_spring_A": (6.0, "A", None),
    "14kg_spring_B": (14.0, "B", None),
    "6kg_k25": (6.0, "B", 25.0),
}
INERTIA_GUESS_KGM2 = TABLE_I_LOADED.inertia_kgm2  # the chirp is sized for Table I's bar, not the truth


# --- the engine's part, in-process ------------------------------------------------------------


def run_protocol(bike: Any, protocol: IdentificationProtocol, configure: Callable[..., Any],
                 extra_knobs: Mapping[str, Any] | None = None, rider_torque: bool = False) -> Recording:
    """One protocol on a backend, as the engine runs it: the sim knobs (`configure`), then per tick
    read → torque(t) through the default limiter (5 N·m, 200 N·m/s) → write, checking the limits.
    `rider_torque` also records the torque sensor (the hands-on variant of the handlebar test)."""
    configure(**{**protocol.sim_knobs, **(extra_knobs or {})})
    dt = 0.001
    limiter = TorqueLimiter(LimiterConfig())
    n = int(round(protocol.duration_s / dt))
    theta_h, theta_m, torque, rider = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    start = None
    for i in range(n):
        sample = bike.read()
        assert sample.usable, sample.detail
        if start is None:
            start = sample
        command = limiter.step(protocol.torque(i * dt), dt).applied_nm
        bike.write(command)
        theta_h[i], theta_m[i], torque[i] = sample.theta_h_rad, sample.theta_m_rad, command
        rider[i] = sample.rider_torque_nm if rider_torque else 0.0
        twist = (sample.theta_m_rad - sample.theta_h_rad) - (start.theta_m_rad - start.theta_h_rad)
        assert protocol.limits.violation(twist, sample.theta_h_rad - start.theta_h_rad) is None
    return Recording(theta_h, theta_m, torque, 1000.0, rider_torque_nm=rider if rider_torque else None)


def identify_all(bike: Any, configure: Callable[..., Any], short: bool = False) -> list[FitResult]:
    """Kind "all": spring, then motor steps sized by the k found, then the handlebar chirp (the
    default protocols, or with `short` each about half as long: one ramp cycle, one pass of
    steps, a 20 s chirp)."""
    spring_protocol = SpringProtocol(cycles=1) if short else default_protocol("spring")
    spring = fit_spring(run_protocol(bike, spring_protocol, configure))
    k = spring.parameters["k_nm_per_rad"]
    motor_protocol = MotorProtocol.for_stiffness(k.value, repeats=1) if short else default_protocol("motor", k_nm_per_rad=k.value)
    motor = fit_motor(run_protocol(bike, motor_protocol, configure), k)
    chirp = HandlebarProtocol(inertia_guess_kgm2=INERTIA_GUESS_KGM2, sweep_s=20.0 if short else 40.0)
    recording = run_protocol(bike, chirp, configure)
    handlebar = fit_handlebar(recording, k, chirp.f1_hz)
    return [spring, motor, handlebar]


def _sim(case: str, seed: int) -> SimBike:
    mass, spring, k = CASES[case]
    rng = np.random.default_rng(seed)
    bike = SimBike(mass_kg=mass, spring=spring, spring_stiffness_nm_per_rad=k, sensors={"seed": int(rng.integers(1 << 30))})
    start = float(rng.uniform(-0.5, 0.5))
    bike.set_state(theta_h_rad=start, theta_m_rad=start)
    return bike


def _parameters(fits: list[FitResult]) -> dict[str, Estimate]:
    return {name: est for fit in fits for name, est in fit.parameters.items()}


def _plant(values: Mapping[str, float]) -> PlantParams:
    return PlantParams(
        loaded=AxisParams(values["J_H_kgm2"], values["C_H_nms_per_rad"], values["f_H_nm"]),
        ideal=TABLE_I_IDEAL,
        motor=AxisParams(values["J_M_kgm2"], values["C_M_nms_per_rad"], values["f_M_nm"]),
        spring_stiffness_nm_per_rad=values["k_nm_per_rad"],
    )


@pytest.fixture(scope="module")
def identified() -> dict[str, tuple[list[FitResult], dict[str, float]]]:
    """The full sequence once per case (seed 7), with the truth it should find."""
    out = {}
    for case in CASES:
        bike = _sim(case, seed=7)
        out[case] = (identify_all(bike, bike.configure), bike.true_parameters())
    return out


# --- accuracy and intervals on the simulated bike ---------------------------------------------


@pytest.mark.parametrize("case", list(CASES))
def test_every_parameter_is_within_the_issues_bar(identified: dict[str, Any], case: str) -> None:
    fits, truth = identified[case]
    found = _parameters(fits)
    assert set(found) == set(PARAMETER_NAMES)
    for name, est in found.items():
        assert est.value == pytest.approx(truth[name], rel=TOLERANCE[name]), name
        assert est.ci95[0] < est.value < est.ci95[1], name


def test_the_truth_lies_inside_the_reported_intervals(identified: dict[str, Any]) -> None:
    """21 intervals (3 cases × 7): the coverage study (module docstring) found 99 %, so 0.2 misses
    are expected here and two or more would happen by chance 1 % of the time."""
    misses = [(case, name) for case, (fits, truth) in identified.items()
              for name, est in _parameters(fits).items() if not est.covers(truth[name])]
    assert len(misses) <= 1, misses


def test_coulomb_and_viscous_friction_are_told_apart(identified: dict[str, Any]) -> None:
    """Dry friction is its own term: folding it into the viscous one would inflate C by
    4f/(π·ω·A) — several times C_M for the motor's ringing, 30 % or more for the bar's chirp."""
    fits, truth = identified["14kg_spring_B"]
    found = _parameters(fits)
    for axis in ("H", "M"):
        assert found[f"f_{axis}_nm"].value == pytest.approx(truth[f"f_{axis}_nm"], rel=0.05)
        assert found[f"C_{axis}_nms_per_rad"].value == pytest.approx(truth[f"C_{axis}_nms_per_rad"], rel=0.15)
    # the spring test's hysteresis is a second, independent measurement of f_M
    hysteresis = fits[0].diagnostics["f_M_from_hysteresis_nm"]["value"]
    assert hysteresis == pytest.approx(truth["f_M_nm"], rel=0.05)


def test_hands_resting_on_the_bar_are_measured_out_with_a_torque_sensor() -> None:
    """A rider holding the bar lightly (K 3 N·m/rad, B 1 N·m·s/rad: five times C_H) during the
    chirp: with the torque sensor's signal in the fit (its 0.5 N·m offset lands in b_H) the bar is
    identified as hands-off; without it the rider's damping is taken for the bar's."""
    bike = _sim("6kg_spring_A", seed=3)
    truth = bike.true_parameters()
    k = Estimate(truth["k_nm_per_rad"], (truth["k_nm_per_rad"] * 0.999, truth["k_nm_per_rad"] * 1.001))
    hold = {"rider_profile": "hold", "rider_params": {"angle_deg": math.degrees(bike.truth.theta_h_rad)},
            "rider": {"stiffness_nm_per_rad": 3.0, "damping_nms_per_rad": 1.0}}
    chirp = HandlebarProtocol(inertia_guess_kgm2=INERTIA_GUESS_KGM2)
    recording = run_protocol(bike, chirp, bike.configure, extra_knobs=hold, rider_torque=True)
    measured = fit_handlebar(recording, k, chirp.f1_hz)
    for name in ("J_H_kgm2", "C_H_nms_per_rad", "f_H_nm"):
        assert measured.parameters[name].value == pytest.approx(truth[name], rel=TOLERANCE[name]), name
    assert measured.diagnostics["torque_offset_nm"]["value"] == pytest.approx(0.5, abs=0.05)  # the sensor offset
    ignored = fit_handlebar(Recording(recording.theta_h_rad, recording.theta_m_rad, recording.motor_torque_nm, 1000.0), k, chirp.f1_hz)
    assert ignored.parameters["C_H_nms_per_rad"].value > 2.0 * truth["C_H_nms_per_rad"]


def test_fits_are_exact_without_quantisation() -> None:
    """With 2²⁴-count encoders the masked, filtered equation error has nothing left to get wrong:
    the motor side (the hardest, ζ ≈ 0.004 against dry friction) comes out within 0.5 %."""
    bike = SimBike(mass_kg=14.0, spring="A", sensors={"encoder_counts_per_rev": 1 << 24, "torque_noise_nm": 0.0})
    truth = bike.true_parameters()
    k = Estimate(truth["k_nm_per_rad"], (truth["k_nm_per_rad"] * 0.9999, truth["k_nm_per_rad"] * 1.0001))
    motor = fit_motor(run_protocol(bike, MotorProtocol.for_stiffness(k.value), bike.configure), k)
    for name, est in motor.parameters.items():
        assert est.value == pytest.approx(truth[name], rel=0.005), name
    # and without k: the fit estimates it from the ringing too
    joint = fit_motor(run_protocol(bike, MotorProtocol.for_stiffness(k.value), bike.configure), None)
    assert joint.diagnostics["k_from_ringing"]["value"] == pytest.approx(truth["k_nm_per_rad"], rel=0.002)


def test_handlebar_fit_reports_a_frequency_response_matching_its_model(identified: dict[str, Any]) -> None:
    fits, _ = identified["6kg_spring_A"]
    frf = fits[2].diagnostics["frequency_response"]
    f = np.asarray(frf["f_hz"])
    coherent = (np.asarray(frf["coherence"]) > 0.95) & (f >= 0.5) & (f <= 3.0)
    assert coherent.sum() >= 10
    gap = np.asarray(frf["measured"]["mag_db"])[coherent] - np.asarray(frf["model"]["mag_db"])[coherent]
    assert np.max(np.abs(gap)) < 1.0  # the bar's FRF θ_H/(k·twist) against 1/(J_H s² + C_H s)


def test_measured_motor_to_bar_response_against_g_m_of_the_identified_set() -> None:
    bike = _sim("6kg_spring_A", seed=11)
    truth = bike.true_parameters()
    chirp = HandlebarProtocol(inertia_guess_kgm2=INERTIA_GUESS_KGM2)
    recording = run_protocol(bike, chirp, bike.configure)
    frf = motor_to_handlebar_response(recording, _plant(truth))
    f = np.asarray(frf["f_hz"])
    coherent = (np.asarray(frf["coherence"]) > 0.95) & (f >= 0.8) & (f <= 3.0)
    gap = np.asarray(frf["measured"]["mag_db"])[coherent] - np.asarray(frf["model"]["mag_db"])[coherent]
    assert coherent.sum() >= 8 and np.max(np.abs(gap)) < 1.0


# --- the DOB on the identified set --------------------------------------------------------------


@pytest.mark.parametrize("case", ["6kg_spring_A", "14kg_spring_B"])
def test_dob_on_the_identified_set_gives_the_closed_loop_of_the_truth(identified: dict[str, Any], case: str) -> None:
    """Both controllers run on the true bike (actual_plant = truth): within 1 dB up to the matching
    band (and up to 2 Hz); Table I's model on the same bike is not, so the bar has teeth."""
    fits, truth_values = identified[case]
    truth = _plant(truth_values)
    identified_set = from_identification("identified", combine(fits)["parameters"], BUILTIN[TABLE_I], mass_kg=CASES[case][0])
    on_truth = AssistConfig(plant=truth, omega_c_hz=4.0)
    on_identified = AssistConfig(plant=identified_set.plant(TABLE_I_IDEAL), omega_c_hz=4.0)
    on_table_i = AssistConfig(plant=BUILTIN[TABLE_I].plant(TABLE_I_IDEAL), omega_c_hz=4.0)
    band = matching_band_hz(on_truth)
    f = np.logspace(-3, math.log10(max(band, 2.0)), 300)
    reference = discrete_closed_loop_response(on_truth, f, actual_plant=truth)
    gap = 20 * np.log10(np.abs(discrete_closed_loop_response(on_identified, f, actual_plant=truth) / reference))
    assert band > 0.0
    assert np.max(np.abs(gap)) < 1.0
    wrong = 20 * np.log10(np.abs(discrete_closed_loop_response(on_table_i, f, actual_plant=truth) / reference))
    assert np.max(np.abs(wrong)) > 1.0


# --- over CAN ---------------------------------------------------------------------------------------


class _FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class _Lockstep(CanBike):
    """CanBike whose write() lets the in-process command-paced emulator answer at once."""

    emulator: BikeEmulator
    fake_clock: _FakeClock

    def write(self, motor_torque_nm: float) -> None:
        super().write(motor_torque_nm)
        self.fake_clock.t += 0.001
        self.emulator.poll(0.0)


@pytest.fixture
def can_rig() -> Iterator[tuple[_Lockstep, BikeEmulator]]:
    channel = f"ident-{uuid.uuid4().hex}"
    clock = _FakeClock()
    bike = _Lockstep(interface="virtual", channel=channel, rx_wait_s=0.0, clock=clock)
    emulator_bus = can.Bus(interface="virtual", channel=channel)
    emulator = BikeEmulator(emulator_bus, _sim("14kg_spring_B", seed=7))
    bike.emulator, bike.fake_clock = emulator, clock
    emulator.start_cycle()
    try:
        yield bike, emulator
    finally:
        bike.close()
        emulator_bus.shutdown()


def test_identification_over_can_gives_the_result_on_sim(can_rig: tuple[_Lockstep, BikeEmulator]) -> None:
    """The same bike (seed 7) behind the DBC, the operator's clamp and stand being the emulator's
    sim knobs, against the same protocols run on the sim directly (the shortened sequence: CAN
    costs ≈ 170 µs a tick in-process). Spring and motor protocols command whole mN·m and come out
    identical; the chirp is rounded to the command frame's 1 mN·m, which moves the bar by a few
    counts: J_H, C_H, f_H then differ by 0.1 %, 1.6 %, 0.4 % — 0.17 of their interval's half-width.
    The bound: half of it (the two results are the same within what either can tell)."""
    bike, emulator = can_rig
    over_can = _parameters(identify_all(bike, emulator.sim.configure, short=True))  # ≈ 170 µs a tick over CAN
    direct = _sim("14kg_spring_B", seed=7)
    on_sim = _parameters(identify_all(direct, direct.configure, short=True))
    for name in PARAMETER_NAMES:
        a, b = over_can[name], on_sim[name]
        assert abs(a.value - b.value) <= 0.5 * b.half_width, name
    assert bike.counters.bad_checksum == bike.counters.bad_counter == bike.counters.stale_samples == 0


# --- protocols ---------------------------------------------------------------------------------------


def test_spring_ramp_is_a_triangle_both_ways_within_its_peak() -> None:
    p = SpringProtocol(peak_torque_nm=2.0, ramp_rate_nm_per_s=1.0, cycles=1, settle_s=0.5)
    assert p.duration_s == pytest.approx(9.0)
    assert [p.torque(t) for t in (0.0, 0.5, 1.5, 2.5, 3.5, 4.5, 5.5, 6.5, 8.5, 9.0)] == pytest.approx(
        [0.0, 0.0, 1.0, 2.0, 1.0, 0.0, -1.0, -2.0, 0.0, 0.0])
    assert max(abs(p.torque(t)) for t in np.arange(0, p.duration_s, 0.01)) <= p.limits.peak_torque_nm


def test_motor_steps_are_sized_for_the_spring_and_capped() -> None:
    soft = MotorProtocol.for_stiffness(16.0711)
    assert soft.step_torques_nm == pytest.approx((0.482, 0.964, 1.446, 1.929), abs=1e-3)  # 0.03…0.12 rad of ringing
    stiff = MotorProtocol.for_stiffness(100.0, max_torque_nm=4.5)
    assert max(stiff.step_torques_nm) == pytest.approx(4.5)
    levels = [stiff.torque(stiff.settle_s + (i + 0.5) * stiff.dwell_s) for i in range(4)]
    assert levels == pytest.approx([stiff.step_torques_nm[0], 0.0, -stiff.step_torques_nm[0], 0.0])
    assert stiff.torque(stiff.duration_s + 1.0) == 0.0


def test_handlebar_chirp_leaves_a_bar_of_the_guessed_inertia_where_it_started() -> None:
    """The torque is J_guess·ẍ_ref: integrated twice over a bar of inertia J_guess it gives back the
    path, which starts and ends at rest — no net impulse, so the free bar cannot drift away."""
    p = HandlebarProtocol(inertia_guess_kgm2=0.6)
    dt = 0.001
    t = np.arange(0.0, p.duration_s, dt)
    torque = np.array([p.torque(x) for x in t])
    speed = np.cumsum(torque) * dt / p.inertia_guess_kgm2
    angle = np.cumsum(speed) * dt
    path = np.array([p.path_rad(x) for x in t])
    assert np.max(np.abs(angle - path)) < 0.01 * p.travel_rad
    assert abs(speed[-1]) < 1e-3 and abs(angle[-1]) < 1e-3
    assert np.max(np.abs(torque)) <= p.limits.peak_torque_nm <= 5.0
    assert np.max(np.abs(path)) <= p.travel_rad


def test_protocols_state_the_sim_knobs_and_what_the_operator_does() -> None:
    for kind in ("spring", "motor"):
        p = default_protocol(kind)
        assert p.sim_knobs == {"handlebar_held": True} and "Clamp the handlebar" in p.instructions
    bar = default_protocol("handlebar")
    assert bar.sim_knobs is FREE_SIM_KNOBS and "front wheel off the ground" in bar.instructions
    SimBike().configure(**bar.sim_knobs)  # every knob exists and is valid
    with pytest.raises(ValueError):
        default_protocol("all")


@pytest.mark.parametrize("make", [
    lambda: SpringProtocol(peak_torque_nm=6.0),
    lambda: SpringProtocol(cycles=0),
    lambda: MotorProtocol(step_torques_nm=(float("nan"),)),
    lambda: MotorProtocol(step_torques_nm=()),
    lambda: HandlebarProtocol(f1_hz=0.2),
    lambda: HandlebarProtocol(torque_nm=4.9, fade_s=0.1),  # so short a fade needs a 14 N·m kick
])
def test_bad_protocols_are_refused(make: Callable[[], object]) -> None:
    with pytest.raises(ValueError):
        make()


def test_limits_name_what_was_exceeded() -> None:
    limits = Limits(peak_torque_nm=3.0, peak_twist_rad=0.3, peak_travel_rad=0.05)
    assert limits.violation(0.29, -0.04) is None
    assert "twist" in (limits.violation(-0.31, 0.0) or "")
    assert "travel" in (limits.violation(0.0, 0.06) or "")
    assert limits.violation(float("nan"), 0.0) is not None


def test_recordings_are_validated_and_their_encoder_grid_read_off() -> None:
    n = 3000
    q = 2 * math.pi / 10_000
    theta = q * np.round(np.sin(np.arange(n) / 300.0) / q) + 0.1234
    rec = Recording(theta, theta + 3 * q, np.zeros(n), 1000.0)
    assert rec.quanta == pytest.approx((q, q))
    coarse = rec.requantised(2, 0.25)  # a grid of 2q whose cell edges fall on no reading
    assert np.abs(coarse.theta_h_rad - theta) == pytest.approx(np.full(n, q / 2))
    counts = (coarse.theta_m_rad - coarse.theta_m_rad[0]) / (2 * q)
    assert counts == pytest.approx(np.round(counts), abs=1e-9)
    with pytest.raises(ValueError):
        Recording(theta, theta[:-1], np.zeros(n), 1000.0)
    with pytest.raises(ValueError):
        Recording(np.full(n, np.nan), theta, np.zeros(n), 1000.0)
    with pytest.raises(ValueError):
        Recording(theta[:100], theta[:100], np.zeros(100), 1000.0)


def _coverage_study(repetitions: int = 30, seed0: int = 4000) -> dict[str, dict[str, int]]:
    """The study behind the module docstring's table (≈ 5 s per run; not collected by pytest)."""
    covered: dict[str, dict[str, int]] = {case: dict.fromkeys(PARAMETER_NAMES, 0) for case in CASES}
    for rep in range(repetitions):
        for case in CASES:
            bike = _sim(case, seed0 + rep)
            fits = identify_all(bike, bike.configure)
            truth = bike.true_parameters()
            for name, est in _parameters(fits).items():
                covered[case][name] += est.covers(truth[name])
    return covered
