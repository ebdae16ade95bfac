"""SimBike: physics sanity, sensors, configuration and determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm

from controller.models import plant_state_space
from controller.params import SPRING_STIFFNESS_NM_PER_RAD, TABLE_I_MOTOR, default_params, handlebar_for_mass
from controller.sample import Health
from hwio import kernels as kn
from hwio.registry import open_backend
from hwio.sim import SimBike
from hwio.experiment import run_closed_loop
from controller.assist import AssistConfig, AssistController

NO_RIDER = {"rider": {"stiffness_nm_per_rad": 0.0, "damping_nms_per_rad": 0.0}}
NO_GROUND = {"scrub_lever_m": 0.0}
IDEAL_SENSORS = {"torque_noise_nm": 0.0, "torque_offset_nm": 0.0, "encoder_counts_per_rev": 1 << 24}


def test_registry_opens_sim_and_time_advances_one_period_per_read() -> None:
    with open_backend("sim", mass_kg=10.0) as bike:
        assert not bike.capabilities.real_hardware  # simulated time
        times = [bike.read().t_s for _ in range(4)]
    assert times == pytest.approx([0.0, 0.001, 0.002, 0.003], abs=1e-12)


def test_released_handlebar_with_friction_comes_to_rest() -> None:
    """A handlebar spun and let go (no rider, no tyre) stops by friction and stays stopped."""
    bike = SimBike(mass_kg=10.0, **NO_RIDER, **NO_GROUND)
    bike.set_state(theta_h_rad=0.1, omega_h_rad_s=2.0, theta_m_rad=0.1, omega_m_rad_s=2.0)
    for _ in range(5000):
        bike.read()
        bike.write(0.0)
    truth = bike.truth
    assert truth.omega_h_rad_s == 0.0 and truth.omega_m_rad_s == 0.0
    # Handlebar and motor coast together (the spring hardly twists): J ω̇ = −C ω − F, which stops
    # after t = τ·ln(1 + ω0·C/F) (τ = J/C) having turned τ(ω0 + F/C)(1 − e^(−t/τ)) − F·t/C.
    bar = handlebar_for_mass(10.0)
    J = bar.inertia_kgm2 + TABLE_I_MOTOR.inertia_kgm2
    C = bar.viscous_nms_per_rad + TABLE_I_MOTOR.viscous_nms_per_rad
    F = bar.coulomb_nm + TABLE_I_MOTOR.coulomb_nm
    tau, w0 = J / C, 2.0
    t_stop = tau * math.log(1 + w0 * C / F)
    travel = tau * (w0 + F / C) * (1 - math.exp(-t_stop / tau)) - F * t_stop / C
    assert truth.theta_h_rad - 0.1 == pytest.approx(travel, rel=0.02)
    resting = truth.theta_h_rad
    for _ in range(500):
        bike.read()
    assert bike.truth.theta_h_rad == resting


def _dominant_frequency_hz(signal: np.ndarray, dt_s: float) -> float:
    spectrum = np.abs(np.fft.rfft(signal - signal.mean()))
    freqs = np.fft.rfftfreq(len(signal), dt_s)
    return float(freqs[spectrum.argmax()])


@pytest.mark.parametrize("spring", ["A", "B"])
def test_motor_on_spring_rings_at_sqrt_k_over_jm(spring: str) -> None:
    """Handlebar held by the load's inertia, motor plucked: it rings at √(k/J_M)/2π."""
    bike = SimBike(mass_kg=40.0, spring=spring, dry_friction_scale=0.0, **NO_RIDER, **NO_GROUND, **IDEAL_SENSORS)
    bike.set_state(theta_m_rad=0.01)
    angles = []
    for _ in range(4000):
        angles.append(bike.read().theta_m_rad)
    expected = math.sqrt(SPRING_STIFFNESS_NM_PER_RAD[spring] / TABLE_I_MOTOR.inertia_kgm2) / (2 * math.pi)
    measured = _dominant_frequency_hz(np.array(angles), 0.001)
    # the handlebar (J = 3.07 kg·m²) moves a little: the two-mass frequency is 0.05 % higher
    assert measured == pytest.approx(expected, abs=0.5)
    assert expected == pytest.approx(17.0 if spring == "B" else 11.7, abs=0.1)


def test_without_friction_rider_and_tyre_the_sim_is_eqs_1_2() -> None:
    """With the nonlinear parts switched off the sim matches the exact ZOH of the linear plant."""
    bike = SimBike(mass_kg=10.0, dry_friction_scale=0.0, **NO_RIDER, **NO_GROUND, **IDEAL_SENSORS)
    A, B, C, _ = plant_state_space(default_params())
    n = A.shape[0]
    M = np.zeros((n + 2, n + 2))
    M[:n, :n], M[:n, n:] = A, B
    E = expm(M * 0.001)
    Ad, Bd = E[:n, :n], E[:n, n:]
    x = np.zeros(n)
    worst = 0.0
    for k in range(1500):
        torque = 0.5 * math.sin(2 * math.pi * 3.0 * k * 0.001)
        sample = bike.read()
        worst = max(worst, abs(sample.theta_h_rad - float(C[0] @ x)), abs(sample.theta_m_rad - float(C[1] @ x)))
        bike.write(torque)
        x = Ad @ x + Bd @ np.array([torque, 0.0])
    assert worst < 5e-4  # rad: the 0.1 ms symplectic-Euler phase error of the 17 Hz mode after 1.5 s, < 1 count


def test_encoders_are_quantised_and_torque_sensor_is_noisy_but_seeded() -> None:
    bike = SimBike(mass_kg=0.0, encoder_counts_per_rev=4096)
    count = 2 * math.pi / 4096
    samples = []
    for _ in range(1500):
        samples.append(bike.read())
    for s in samples:
        assert s.theta_h_rad / count == pytest.approx(round(s.theta_h_rad / count), abs=1e-9)
    truth_torque = bike.truth.rider_torque_nm
    assert samples[-1].rider_torque_nm != truth_torque  # noise and offset
    again = SimBike(mass_kg=0.0, encoder_counts_per_rev=4096)
    assert [again.read().rider_torque_nm for _ in range(1500)] == [s.rider_torque_nm for s in samples]


def test_a_bike_without_a_torque_sensor_samples_none_flagged_but_usable_and_the_truth_keeps_t_h() -> None:
    with_sensor = SimBike(mass_kg=10.0)
    without = SimBike(mass_kg=10.0, torque_sensor=False)
    for _ in range(800):
        a, b = with_sensor.read(), without.read()
    assert b.rider_torque_nm is None and b.health == Health.NO_TORQUE_SENSOR and b.usable and b.detail == ""
    assert (b.theta_h_rad, b.theta_m_rad, b.roll_rad) == (a.theta_h_rad, a.theta_m_rad, a.roll_rad)  # the same bike otherwise
    assert without.truth.rider_torque_nm == with_sensor.truth.rider_torque_nm != 0.0  # the rider still pushes
    st = without.arrays[0]
    assert math.isnan(st[kn.S_MEAS_TORQUE]) and st[kn.S_RIDER_TRUE] == without.truth.rider_torque_nm
    assert without.last_sample() == b
    without.configure(torque_sensor=True)  # fitted between ticks: the next sample reads it
    assert without.read().rider_torque_nm == pytest.approx(with_sensor.read().rider_torque_nm)


def test_the_torque_sensor_knob_takes_only_a_bool() -> None:
    bike = SimBike()
    for bad in (0, 1, "false", None):
        with pytest.raises(ValueError, match="torque_sensor"):
            bike.configure(torque_sensor=bad)
        assert bike.sim_config.torque_sensor is True
    assert bike.configure(torque_sensor=False).torque_sensor is False and bike.sim_config.as_dict()["torque_sensor"] is False


def test_without_a_torque_sensor_the_delayed_sample_has_no_torque_either() -> None:
    bike = SimBike(mass_kg=10.0, torque_sensor=False, transport_delay_samples=1)
    samples = [bike.read() for _ in range(5)]
    assert all(s.rider_torque_nm is None and s.health == Health.NO_TORQUE_SENSOR for s in samples)
    assert samples[-1].age_s == pytest.approx(0.001)
    bike.configure(torque_sensor=True)  # the delay line held the readings: the first one is a number, not NaN
    assert math.isfinite(bike.read().rider_torque_nm)  # type: ignore[arg-type]


def test_transport_delay_returns_the_previous_measurement_with_its_age() -> None:
    fresh = SimBike(mass_kg=0.0, rider_profile="sine", rider_params={"amplitude_deg": 20, "freq_hz": 2})
    late = SimBike(mass_kg=0.0, rider_profile="sine", rider_params={"amplitude_deg": 20, "freq_hz": 2}, transport_delay_samples=1)
    a = [fresh.read() for _ in range(300)]
    b = [late.read() for _ in range(300)]
    assert [s.theta_h_rad for s in b[1:]] == [s.theta_h_rad for s in a[:-1]]
    assert b[5].age_s == pytest.approx(0.001) and a[5].age_s == 0.0


def test_two_identical_runs_give_identical_numbers() -> None:
    def run() -> list[float]:
        bike = SimBike(mass_kg=10.0)
        record = run_closed_loop(bike, AssistController(AssistConfig(omega_c_hz=4.0)), 3000)
        return record.theta_h_rad + record.motor_torque_nm + record.rider_torque_measured_nm

    assert run() == run()


def test_configure_validates_and_applies_between_ticks() -> None:
    bike = SimBike()
    assert bike.sim_config.mass_kg == 0.0
    new = bike.configure(mass_kg=10.0, spring="A", torque_noise_nm=0.0, speed_m_s=1.0)
    assert (new.mass_kg, new.spring, new.sensors.torque_noise_nm, new.ground.speed_m_s) == (10.0, "A", 0.0, 1.0)
    assert bike.sim_config is new
    for bad, match in [
        ({"mass_kg": -1.0}, "mass"),
        ({"mass_kg": 41.0}, "mass"),
        ({"spring": "C"}, "spring"),
        ({"rider_profile": "zigzag"}, "rider profile"),
        ({"rider_params": {"amplitude": 3}}, "parameters"),
        ({"torque_noise_nm": -0.1}, "torque_noise_nm"),
        ({"warp_drive": 1}, "unknown simulation knob"),
        ({"sample_hz": 500.0}, "sample_hz"),
        # ground knobs that changed nothing are gone (issue 25): the rolling bike has its own geometry
        ({"ground": {"wheelbase_m": 1.2}}, "unknown ground knob 'wheelbase_m'"),
        ({"steering_axis_tilt_deg": 10.0}, "unknown simulation knob 'steering_axis_tilt_deg'"),
        ({"ground": {"scrub_speed_ref_m_s": 1.0}}, "unknown ground knob 'scrub_speed_ref_m_s'"),
    ]:
        with pytest.raises(ValueError, match=match):
            bike.configure(**bad)
        assert bike.sim_config is new  # a rejected change changes nothing
    changed = bike.configure(rider_profile="step")
    assert changed.rider_profile == "step" and changed.rider_params == {}
    assert isinstance(bike.sim_config.as_dict()["ground"], dict)


@pytest.mark.parametrize(
    "profile,params",
    [
        ("hold", {"angle_deg": 10}),
        ("alternating_30deg", {}),
        ("sine", {"amplitude_deg": 20, "freq_hz": 0.5}),
        ("chirp", {"amplitude_deg": 10, "f0_hz": 0.1, "f1_hz": 2.0, "duration_s": 5.0}),
        ("step", {"step_deg": 15, "at_s": 0.2}),
    ],
)
def test_every_profile_moves_the_handlebar_towards_its_aim(profile: str, params: dict[str, float]) -> None:
    bike = SimBike(mass_kg=0.0, rider_profile=profile, rider_params=params)
    errors = []
    for _ in range(3000):
        bike.read()
        truth = bike.truth
        errors.append(abs(truth.theta_ref_rad - truth.theta_h_rad))
    assert all(math.isfinite(e) for e in errors)
    # the scrub makes the rider lag by up to T_scrub/K ≈ 9°, never more than 15°
    assert max(errors[1000:]) < math.radians(15)


def test_recorded_profile_from_csv(tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "aim.csv"
    path.write_text("t_s,theta_deg\n0,0\n1,20\n2,20\n")
    bike = SimBike(mass_kg=0.0, rider_profile="recorded", rider_params={"path": str(path)})
    for _ in range(2000):
        bike.read()
    assert bike.truth.theta_ref_rad == pytest.approx(math.radians(20))
    assert math.degrees(bike.truth.theta_h_rad) > 10
    bad = tmp_path / "bad.csv"
    bad.write_text("time,angle\n0,0\n")
    with pytest.raises(ValueError, match="t_s and theta_deg"):
        SimBike(rider_profile="recorded", rider_params={"path": str(bad)})
    secret = tmp_path / "shadow"  # any file the server can read, named by a client
    secret.write_text("root:$6$saltsalt$hashhashhash:19000:0:99999:7:::\n")
    with pytest.raises(ValueError, match="not a recorded profile") as refused:
        SimBike(rider_profile="recorded", rider_params={"path": str(secret)})
    assert "hashhash" not in str(refused.value) and "root:" not in str(refused.value)  # its first line is not echoed


def test_non_finite_command_is_taken_as_zero_and_counted() -> None:
    bike = SimBike()
    bike.read()
    bike.write(float("nan"))
    assert bike.truth.motor_torque_nm == 0.0
    assert bike.counters.extra["nonfinite_commands"] == 1
    assert bike.read().health == Health.OK


def test_roll_at_standstill_is_the_static_lean() -> None:
    """(The rolling bike's roll is tested in tests/hwio/test_sim_rolling.py.)"""
    still = SimBike(mass_kg=0.0, static_roll_rad=-0.03)
    samples = [still.read() for _ in range(3000)]
    assert all(s.roll_rad == pytest.approx(-0.03) for s in samples)


def test_lean_torque_biases_the_rider_torque_needed_to_hold_the_bar() -> None:
    """Held leaning right (φ < 0) the bar wants to steer right: the rider holds it with T_H > 0.

    (No tyre scrub here: at standstill the stuck contact patch would take part of it.)
    """
    bike = SimBike(
        mass_kg=10.0, static_roll_rad=-0.03, rider_profile="hold", torque_noise_nm=0.0, torque_offset_nm=0.0, **NO_GROUND
    )
    for _ in range(3000):
        sample = bike.read()
    expected = -bike.sim_config.ground.lean_torque_nm(10.0, -0.03)
    assert expected > 0.5
    # dry friction of both axes (coupled by the spring) may take up to f_H + f_M of it
    friction = bike.sim_config.handlebar.coulomb_nm + TABLE_I_MOTOR.coulomb_nm
    assert expected - friction - 0.01 <= sample.rider_torque_nm <= expected + 0.01


def test_with_the_nonlinear_parts_off_the_assisted_sim_matches_controller_linear_sim() -> None:
    """SimBike + AssistController against controller.linear_sim (Section V-B), same open-loop rider torque.

    The remaining difference is the rider torque: continuous here, held per period there.
    """
    from controller.linear_sim import simulate

    config = AssistConfig(omega_c_hz=8.0).with_paper_target()  # an assist that does something (the default barely does)
    linear = simulate(config, duration_s=10.0)
    bike = SimBike(
        mass_kg=10.0, rider_profile="torque_sine", rider_params={}, dry_friction_scale=0.0, **NO_GROUND, **IDEAL_SENSORS
    )
    record = run_closed_loop(bike, AssistController(config), 10_000, clip_nm=1e9)
    peak = float(np.abs(linear.theta_assisted_rad).max())
    worst = float(np.abs(np.array(record.theta_h_rad) - linear.theta_assisted_rad).max())
    assert peak > 0.05 and worst < 0.01 * peak
    assert bike.truth.theta_ref_rad is None  # an open-loop torque rider aims at nothing


def test_a_non_finite_state_is_reported_implausible_not_raised() -> None:
    bike = SimBike()
    bike.set_state(theta_h_rad=float("nan"))
    sample = bike.read()
    assert sample.health == Health.IMPLAUSIBLE and not sample.usable and "not finite" in sample.detail


def test_rest_puts_the_rig_at_rest_where_it_stands_and_keeps_time_configuration_and_profile() -> None:
    """SimBike.rest (POST /api/sim/rest): bar and motor at 0 rad and still, the patch untwisted, the
    rig's static lean, no torque, nothing held back by the transport delay; time and knobs kept."""
    bike = SimBike(mass_kg=10.0, rider_profile="sine", transport_delay_samples=1, static_roll_rad=0.1)
    for _ in range(700):
        bike.read()
        bike.write(2.0)
    before = bike.truth
    assert abs(before.theta_h_rad) > 0.05 and before.tyre_twist_rad != 0.0 and before.motor_torque_nm == 2.0
    config = bike.sim_config
    bike.rest()
    truth = bike.truth
    assert (truth.theta_h_rad, truth.omega_h_rad_s, truth.theta_m_rad, truth.omega_m_rad_s) == (0.0, 0.0, 0.0, 0.0)
    assert (truth.tyre_twist_rad, truth.motor_torque_nm) == (0.0, 0.0)
    assert (truth.roll_rad, truth.roll_rate_rad_s) == (0.1, 0.0)
    assert truth.t_s == before.t_s and bike.sim_config is config
    assert truth.theta_ref_rad == before.theta_ref_rad  # the profile runs on in time
    sample = bike.read()  # the next period starts from rest: not the measurement the delay held back
    assert sample.age_s == 0.0 and abs(sample.theta_h_rad) < 1e-3 and sample.t_s == pytest.approx(before.t_s + 1e-3)


def test_at_rest_a_rider_holding_0_keeps_the_bar_there() -> None:
    bike = SimBike(mass_kg=10.0, rider_profile="sine")
    for _ in range(500):
        bike.read()
    bike.configure(rider_profile="hold", rider_params={"angle_deg": 0.0})
    bike.rest()
    assert {bike.read().theta_h_rad for _ in range(500)} == {0.0}
    assert bike.truth.omega_h_rad_s == 0.0
