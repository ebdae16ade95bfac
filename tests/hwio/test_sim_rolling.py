"""SimBike at speed: the rolling Whipple bike of hwio.rolling behind the seam, with the slalom rider."""

from __future__ import annotations

import math

import pytest

from controller.sample import Health
from hwio import kernels as kn
from hwio import rider_balance as rb
from hwio import rolling
from hwio.sim import SimBike

COURSE = {"cones": 4, "first_cone_x_m": 8.0}


def test_the_slalom_on_simbike_is_hwio_rider_balance_ride_slalom_bit_for_bit() -> None:
    """The other driver of the same model (RollingBike + preview rider, tick by tick): with the assist
    off, SimBike's slalom rider at 3 m/s gives the very same rider torque, roll and path."""
    speed = 3.0
    course = rb.SlalomCourse(**COURSE)
    reference = rolling.RollingBike("toddler_ebike", front_load_kg=10.0, speed_m_s=speed)
    rider = rb.preview_rider(reference.canonical, reference.drive, reference.bicycle, speed)
    record: dict[str, list[float]] = {}
    summary = rb.ride_slalom(reference, rb.pack_preview_rider(rider, course, reference.period_s), course, record=record)
    assert summary.finite and summary.path_error_rms_m < 0.25 * course.lateral_offset_m
    bike = SimBike(mass_kg=10.0, speed_m_s=speed, rider_profile="slalom", rider_params=COURSE)
    st, p, _, _ = bike.arrays
    state, params = st[kn.S_ROLLING:kn.S_ROLLING + rolling.STATE_SIZE], p[kn.P_ROLLING:]
    torque, roll, y = [], [], []
    for _ in record["t_s"]:
        bike.read()
        truth = bike.truth
        torque.append(truth.rider_torque_nm)
        roll.append(truth.roll_rad)
        y.append(rolling.front_contact_y(state, params))
        bike.write(0.0)
    assert torque == record["rider_torque_nm"] and roll == record["roll_rad"] and y == record["y_m"]


def test_the_sample_of_a_rolling_bike_is_its_steer_motor_and_roll() -> None:
    bike = SimBike(mass_kg=10.0, speed_m_s=3.0, rider_profile="slalom", rider_params=COURSE, torque_noise_nm=0.0,
                   torque_offset_nm=0.0, encoder_counts_per_rev=1 << 24)
    for _ in range(3000):
        sample = bike.read()
        bike.write(0.0)
    truth = bike.truth
    count = 2 * math.pi / (1 << 24)
    assert sample.health == Health.OK and abs(truth.roll_rad) > 1e-3
    assert abs(sample.theta_h_rad - truth.theta_h_rad) <= count / 2 and abs(sample.theta_m_rad - truth.theta_m_rad) <= count / 2
    assert (sample.roll_rad, sample.roll_rate_rad_s) == (truth.roll_rad, truth.roll_rate_rad_s)
    assert sample.rider_torque_nm == truth.rider_torque_nm and truth.theta_ref_rad is None
    assert truth.ground_torque_nm == 0.0 and truth.tyre_twist_rad == 0.0  # no scrub on a rolling wheel


def test_the_speed_knob_selects_the_model_and_carries_the_handlebar_over() -> None:
    bike = SimBike(mass_kg=10.0, rider_profile="hold", rider_params={"angle_deg": 10.0}, torque_noise_nm=0.0)
    for _ in range(1500):
        bike.read()
    standing = bike.truth
    assert standing.theta_h_rad > 0.03  # turned towards the aim (against the sticking tyre patch)
    bike.configure(speed_m_s=3.0)
    assert bike.truth.theta_h_rad == standing.theta_h_rad and bike.truth.theta_m_rad == standing.theta_m_rad
    for _ in range(200):
        bike.read()
    moving = bike.truth
    assert bike.position[0] > 0.5 and abs(moving.roll_rad) > 1e-4  # it rolls forward and leans (it does not balance)
    bike.configure(speed_m_s=0.0)
    assert bike.truth.theta_h_rad == moving.theta_h_rad and bike.truth.roll_rad == moving.roll_rad
    assert bike.position == (0.0, 0.0, 0.0)


def test_an_unbalanced_rolling_bike_falls_over_and_lies_there_implausible() -> None:
    bike = SimBike(mass_kg=10.0, speed_m_s=2.0, rider_profile="hold", static_roll_rad=0.02)
    samples = [bike.read() for _ in range(4000)]
    fallen = [s for s in samples if s.health == Health.IMPLAUSIBLE]
    assert fallen and "fell over" in fallen[0].detail
    assert all(math.isfinite(s.roll_rad) for s in samples) and samples[-1].roll_rad == samples[-2].roll_rad


@pytest.mark.parametrize("knobs", [
    {"rider_profile": "slalom"},  # the slalom rider needs a rolling bike
    {"speed_m_s": 2.0, "handlebar_held": True},  # the clamp is the standstill rig's
    {"speed_m_s": 2.0, "rider_profile": "slalom", "rider_params": {"cones": 0}},
    {"speed_m_s": 2.0, "rider_profile": "slalom", "rider_params": {"sample_s": 0.0015}},  # not a whole number of periods
    {"speed_m_s": 2.0, "rider_profile": "slalom", "rider_params": {"preview_s": 5.0, "sample_s": 0.01}},  # 500 states
    {"speed_m_s": 2.0, "rider_profile": "slalom", "rider_params": {"lean": 1.0}},
])
def test_bad_rolling_knobs_are_refused(knobs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        SimBike(**knobs)


def test_the_wheel_speed_in_the_sample_is_the_rolling_bikes_and_zero_at_standstill() -> None:
    bike = SimBike(mass_kg=10.0, rider_profile="hold", torque_noise_nm=0.0)
    assert bike.read().speed_m_s == 0.0  # the standstill rig
    bike.configure(speed_m_s=3.0)
    sample = bike.read()
    assert sample.speed_m_s == bike.arrays[0][kn.S_ROLLING + rolling.SPEED] == pytest.approx(3.0)
    bike.configure(speed_m_s=5.0)  # the rider pedals up to it: v follows with τ_v = 2 s, no jump
    speeds = []
    for _ in range(1000):
        speeds.append(bike.read().speed_m_s)
        bike.write(0.0)
    assert all(b > a for a, b in zip(speeds, speeds[1:]))
    assert speeds[-1] == pytest.approx(5.0 - 2.0 * math.exp(-0.5), rel=1e-3)  # after 1 s
    assert bike.last_sample().speed_m_s == speeds[-1] and bike.last_sample().health == Health.OK
    bike.configure(speed_m_s=0.0)
    assert bike.read().speed_m_s == 0.0


def test_after_a_rest_the_slalom_ride_is_a_fresh_ride_from_where_the_bike_stands() -> None:
    """SimBike.rest on the rolling bike: upright, still, heading 0, at its set speed, where it is; the
    slalom rider's own state afresh and its course from there: the ride that follows is a fresh
    bike's (to the rounding of the course's origin: one encoder count at most)."""
    def ride(bike: SimBike) -> list[tuple[float, float]]:
        out = []
        for _ in range(4000):
            bike.write(0.0)
            sample = bike.read()
            out.append((sample.theta_h_rad, sample.roll_rad))
        return out

    fresh = SimBike(mass_kg=10.0, speed_m_s=4.0, rider_profile="slalom")
    fresh.read()
    moved = SimBike(mass_kg=10.0, speed_m_s=4.0, rider_profile="slalom")
    for _ in range(2345):
        moved.read()
        moved.write(0.3)  # pushed off its line
    x, y, heading = moved.position
    assert heading != 0.0 and x > 5.0
    moved.rest()
    truth = moved.truth
    assert (truth.theta_h_rad, truth.omega_h_rad_s, truth.roll_rad, truth.roll_rate_rad_s) == (0.0, 0.0, 0.0, 0.0)
    assert moved.position == (x, y, 0.0)
    assert moved.arrays[0][kn.S_ROLLING + rolling.SPEED] == 4.0
    a, b = ride(fresh), ride(moved)
    assert max(abs(p[0] - q[0]) for p, q in zip(a, b)) <= 2 * math.pi / 10_000 + 1e-12
    assert max(abs(p[1] - q[1]) for p, q in zip(a, b)) < 1e-4
    assert max(abs(p[1]) for p in b) > 0.05  # it did ride the slalom


def test_a_fallen_bike_at_rest_stands_up_again() -> None:
    bike = SimBike(mass_kg=10.0, speed_m_s=2.0, rider_profile="hold", static_roll_rad=0.02)
    for _ in range(4000):
        bike.read()
    assert bike.read().health == Health.IMPLAUSIBLE  # an aim rider does not balance: it fell
    bike.rest()
    sample = bike.read()
    assert sample.health == Health.OK and sample.roll_rad == 0.0 and sample.speed_m_s == 2.0  # upright, rolling
