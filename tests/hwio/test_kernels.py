"""The simulated bike's kernels: compiled against pure Python (`.py_func`) bit for bit, the noise
generator against Random123's known answers and the normal distribution, the profiles against
their closed forms and derivatives, the toddler against `hwio.toddler`."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from hwio import kernels as kn
from hwio import rider as rd
from hwio import rider_balance as rb
from hwio import rolling
from hwio.sim import SimBike
from hwio.toddler import ToddlerGrab
from tests.controller.test_kernels import both

# Random123's kat_vectors for philox4x32-10: counter, key, output
PHILOX_KAT = [
    ((0, 0, 0, 0), (0, 0), (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)),
    ((0xFFFFFFFF,) * 4, (0xFFFFFFFF,) * 2, (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)),
    ((0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344), (0xA4093822, 0x299F31D0), (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1)),
]


@pytest.mark.parametrize(("counter", "key", "expected"), PHILOX_KAT)
def test_philox_gives_random123s_known_answers(counter: tuple[int, ...], key: tuple[int, ...], expected: tuple[int, ...]) -> None:
    words = [np.uint64(v) for v in (*counter, *key)]
    assert tuple(int(w) for w in kn.philox4x32_10(*words)) == expected
    assert tuple(int(w) for w in kn.philox4x32_10.py_func(*words)) == expected


def test_the_noise_is_standard_normal_and_a_function_of_seed_and_tick_only() -> None:
    lo, hi = kn.seed_words(12345)
    z = np.array([kn.gaussian_noise(lo, hi, float(k)) for k in range(40_000)])
    assert abs(z.mean()) < 4.0 / math.sqrt(z.size) and abs(z.std() - 1.0) < 0.02
    assert abs(np.corrcoef(z[:-1], z[1:])[0, 1]) < 4.0 / math.sqrt(z.size)
    assert stats.kstest(z, "norm").pvalue > 1e-3
    for k in (0, 1, 2**32 + 5, 10**12):  # beyond 32 bits of counter too
        both(kn.gaussian_noise, lo, hi, float(k))
    # the same (seed, tick) gives the same number whenever it is drawn; another seed another number
    assert kn.gaussian_noise(lo, hi, 777.0) == z[777]
    assert kn.gaussian_noise(*kn.seed_words(12346), 777.0) != z[777]
    assert kn.seed_words(-1) == (float(0xFFFFFFFF), float(0xFFFFFFFF)) and kn.seed_words(2**64 + 3) == kn.seed_words(3)


def test_the_torque_sensor_reads_the_rider_torque_plus_offset_plus_the_seeded_noise_of_the_tick() -> None:
    bike = SimBike(mass_kg=10.0, seed=7, torque_noise_nm=0.05, torque_offset_nm=0.5)
    lo, hi = kn.seed_words(7)
    for k in range(300):
        truth_torque = None if k == 0 else bike.truth.rider_torque_nm
        sample = bike.read()
        truth_torque = bike.truth.rider_torque_nm
        assert sample.rider_torque_nm == truth_torque + 0.5 + kn.gaussian_noise(lo, hi, float(k)) * 0.05
        assert bike.arrays[0][kn.S_RIDER_TRUE] == truth_torque  # the truth, kept beside the measurement
        bike.write(0.1)


def test_without_a_torque_sensor_the_kernels_measure_nan_with_a_healthy_state() -> None:
    bike = SimBike(mass_kg=10.0, torque_sensor=False)
    st, p, rp, table = bike.arrays
    for _ in range(50):
        values = kn.sim_read(st, p, rp, table)
        kn.sim_write(st, p, 0.2)
    t_s, theta_h, theta_m, torque, roll, roll_rate, speed, age, health = values
    assert math.isnan(torque) and health == kn.HEALTH_OK and speed == 0.0 and age == 0.0
    assert math.isfinite(theta_h) and st[kn.S_RIDER_TRUE] == bike.truth.rider_torque_nm


PROFILE_CASES = [
    ("hold", {"angle_deg": 12.0}),
    ("alternating_30deg", {"amplitude_deg": 30.0, "ccw_stroke_s": 1.2, "cw_stroke_s": 2.5, "dwell_s": 0.5}),
    ("sine", {"amplitude_deg": 20.0, "freq_hz": 0.7}),
    ("chirp", {"amplitude_deg": 10.0, "f0_hz": 0.1, "f1_hz": 3.0, "duration_s": 4.0}),
    ("step", {"step_deg": -8.0, "at_s": 0.3}),
]


def _recorded(tmp_path) -> rd.Profile:  # type: ignore[no-untyped-def]
    path = tmp_path / "aim.csv"
    path.write_text("t_s,theta_deg\n0.2,0\n0.7,10\n1.0,-5\n1.7,20\n2.5,0\n")
    return rd.recorded_profile(str(path))


def test_every_aim_profile_kernel_equals_its_python_form_and_its_rate_is_the_slope_of_its_aim(tmp_path) -> None:  # type: ignore[no-untyped-def]
    profiles = [rd.make_profile(name, params) for name, params in PROFILE_CASES] + [_recorded(tmp_path)]
    times = np.linspace(-0.5, 12.0, 2501)
    for profile in profiles:
        rp = profile.array(t0_s=0.4)
        for t in times:
            both(rd.profile_aim, rp, profile.table, float(t))
            both(rd.rider_torque, rp, profile.table, float(t) + 0.4, 0.01, -0.2)
        # the whole-run form (the analysis's aim of every sample) is the per-sample one, bit for bit
        aims = both(rd.profile_aims, rp, profile.table, times)
        assert np.array_equal(aims, [rd.profile_aim(rp, profile.table, max(float(t) - 0.4, 0.0))[0] for t in times])
        # ω_ref is dθ_ref/dt wherever the aim is smooth (one-sided differences agree: no step, no kink)
        h = 1e-6
        for t in times[::25]:
            now, up, down = profile(float(t))[0], profile(float(t) + h)[0], profile(float(t) - h)[0]
            right, left = (up - now) / h, (now - down) / h
            if abs(right - left) < 1e-3:
                assert profile(float(t))[1] == pytest.approx(0.5 * (right + left), abs=1e-4)
    sine = rd.sine_profile(amplitude_deg=20.0, freq_hz=0.7)
    assert sine(1.3) == pytest.approx((math.radians(20.0) * math.sin(2 * math.pi * 0.7 * 1.3),
                                       math.radians(20.0) * 2 * math.pi * 0.7 * math.cos(2 * math.pi * 0.7 * 1.3)))
    recorded = _recorded(tmp_path)
    assert recorded(0.0) == (0.0, 0.0) and recorded(0.85) == pytest.approx((math.radians(2.5), math.radians(-50.0)))
    assert recorded(9.0) == (0.0, 0.0)


def test_the_rider_kernel_is_the_clipped_impedance_around_the_aim_or_the_open_loop_torque() -> None:
    impedance = rd.RiderImpedance(stiffness_nm_per_rad=20.0, damping_nms_per_rad=6.0, max_torque_nm=25.0)
    rider = rd.Rider("sine", {"amplitude_deg": 20.0, "freq_hz": 0.5, "t0_s": 1.0}, impedance)
    aim, rate = rd.sine_profile(20.0, 0.5)(0.75)
    assert rider.torque(1.75, 0.1, 0.2) == pytest.approx(20.0 * (aim - 0.1) + 6.0 * (rate - 0.2))
    assert rider.torque(0.5, 0.1, 0.2) == pytest.approx(20.0 * (0.0 - 0.1) + 6.0 * (0.0 - 0.2))  # before t0: the initial aim
    assert rider.torque(1.75, -5.0, 0.0) == 25.0 and rider.aim_rad(0.2) == 0.0
    torque = rd.Rider("torque_sine", {"amplitude_nm": 2.0, "freq_hz": 1.0, "ramp_s": 2.0, "t0_s": 1.0}, impedance)
    assert torque.torque(2.25, 1.0, 1.0) == pytest.approx(2.0 * 0.625 * math.sin(2 * math.pi * 1.25))
    assert torque.torque(0.5, 1.0, 1.0) == 0.0 and torque.aim_rad(3.0) is None
    chirp = rd.torque_chirp_profile(amplitude_nm=0.3)
    for t in np.linspace(0.0, 25.0, 301):
        both(rd.open_loop_torque, chirp.array(), float(t))
        both(rd.open_loop_torque, rd.torque_sine_profile(0.5, 0.3, 0.0).array(), float(t))


@pytest.mark.parametrize("grab", [ToddlerGrab(5.0, 0.3, 0.4), ToddlerGrab(-3.0, 0.2, 1.0, 3.0), ToddlerGrab()])
def test_the_toddler_kernel_is_hwio_toddlers_grab(grab: ToddlerGrab) -> None:
    bike = SimBike(toddler=grab)
    _, p, _, _ = bike.arrays
    reference = grab.torque_function()
    for t in np.linspace(0.0, 2.0, 801):
        value = both(kn.toddler_torque, p, float(t))
        assert value == (reference(float(t)) if reference is not None else 0.0)


def test_the_dry_friction_step_sticks_breaks_away_slides_and_never_reverses() -> None:
    """The one Karnopp step of both bikes: J = 0.003 kg·m², f = 0.1 N·m sliding, 0.15 N·m breakaway, h = 0.1 ms."""
    j, f, f_static, h, window = 0.003, 0.1, 0.15, 1e-4, rolling.STICK_WINDOW_RAD_S

    def step(rate: float, force: float) -> float:
        return float(both(rolling.dry_friction_step, rate, force, j, f, f_static, h, window))

    assert step(0.0, 0.15) == 0.0 and step(5e-6, -0.12) == 0.0  # at rest, below breakaway: it sticks
    assert step(0.0, 0.25) == h * (0.25 - f) / j and step(0.0, -0.25) == h * (-0.25 + f) / j  # breaks away against f
    assert step(0.5, 0.0) == 0.5 + h * (0.0 - f) / j  # sliding: friction against the motion, not the torque
    assert step(-0.5, 1.0) == -0.5 + h * (1.0 + f) / j
    assert step(0.5, -100.0) == 0.0 and step(-0.5, 100.0) == 0.0  # a step that would reverse the axis stops it
    with pytest.raises(ZeroDivisionError):  # Python's error model in both forms
        rolling.dry_friction_step(0.0, 1.0, 0.0, f, f_static, h, window)


def _step_both(bike: SimBike, ticks: int, command: float) -> None:
    """Advance the bike with compiled and pure-Python kernels side by side, asserting equal arrays."""
    for k in range(ticks):
        st, p, rp, table = bike.arrays
        both(kn.sim_read, st, p, rp, table)
        both(kn.sample_values, st, p)
        both(kn.rider_torque_now, st, p, rp, table)
        both(kn.roll_now, st, p)
        both(kn.speed_now, st, p)
        both(kn.sim_write, st, p, command * math.sin(0.02 * k) if k % 250 else math.nan)


@pytest.mark.parametrize("knobs", [
    {"mass_kg": 10.0, "stiction_ratio": 1.3, "static_roll_rad": 0.02},
    {"mass_kg": 3.0, "rider_profile": "chirp", "rider_params": {}, "grab_torque_nm": 4.0, "grab_start_s": 0.1,
     "transport_delay_samples": 1},
    {"mass_kg": 10.0, "rider_profile": "torque_chirp", "rider_params": {"amplitude_nm": 0.5}, "handlebar_held": True},
    {"mass_kg": 10.0, "torque_sensor": False, "transport_delay_samples": 1},
], ids=["alternating", "chirp_toddler_delay", "held", "no_torque_sensor"])
def test_the_standstill_period_kernels_equal_their_python_form(knobs: dict[str, object]) -> None:
    bike = SimBike(**knobs)
    _step_both(bike, 400, 3.0)
    st, p, rp, table = bike.arrays
    both(kn.standstill_period, st, p, rp, table)
    both(kn.measure, st, p, rp, table)


def test_the_rolling_period_kernels_equal_their_python_form() -> None:
    bike = SimBike(mass_kg=10.0, speed_m_s=3.0, rider_profile="slalom", rider_params={"cones": 3},
                   grab_torque_nm=2.0, grab_start_s=0.1)
    _step_both(bike, 300, 1.0)
    st, p, rp, table = bike.arrays
    both(kn.rolling_period, st, p, rp, table)
    bike_state, params = st[kn.S_ROLLING:kn.S_ROLLING + rolling.STATE_SIZE], p[kn.P_ROLLING:]
    both(rolling.step, bike_state, params, 1.0, -0.5, 0.1, 3.0, 0.001, 10)
    both(rolling.front_contact_x, bike_state, params)
    both(rolling.front_contact_y, bike_state, params)
    preview = rp[kn.SLALOM_PREVIEW:]
    for k in range(60):
        both(rb.preview_rider_step, st[kn.S_PREVIEW:kn.S_PREVIEW + 4], preview, 0.01, 0.02, 0.0, -0.1, 0.05, 0.3,
             12.0 + 0.05 * k, 3.0)
    for x in np.linspace(0.0, 60.0, 121):
        both(rb.course_lateral_m, float(x), 10.0, 5.0, 0.5, 8.0)
