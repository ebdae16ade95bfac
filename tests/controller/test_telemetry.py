"""The telemetry row: every value lands in the column of its name, whatever the order of FIELDS."""

from __future__ import annotations

from controller.sample import Health, SensorSample
from controller.telemetry import COLUMN, FIELDS, N_FIELDS, telemetry_row


def test_a_sample_row_puts_each_value_in_its_named_column() -> None:
    sample = SensorSample(t_s=1.5, theta_h_rad=0.1, theta_m_rad=0.2, rider_torque_nm=0.3, roll_rad=0.4,
                          roll_rate_rad_s=0.5, speed_m_s=3.25, health=Health.OK)
    row = telemetry_row(sample, estimate_nm=0.6, command_nm=0.7, applied_nm=0.8, safe=True)
    assert len(row) == N_FIELDS == len(set(FIELDS))
    expected = {"t_s": 1.5, "theta_h_rad": 0.1, "theta_m_rad": 0.2, "rider_torque_nm": 0.3, "rider_torque_est_nm": 0.6,
                "assist_cmd_nm": 0.7, "assist_torque_nm": 0.8, "roll_rad": 0.4, "roll_rate_rad_s": 0.5,
                "speed_m_s": 3.25, "safe_state": 1.0}
    assert {name: row[COLUMN[name]] for name in FIELDS} == expected


def test_absent_sensors_and_a_failed_read_are_none() -> None:
    bare = SensorSample(t_s=0.0, theta_h_rad=0.0, theta_m_rad=0.0, rider_torque_nm=None, health=Health.NO_TORQUE_SENSOR)
    row = telemetry_row(bare, 0.0, 0.0, 0.0, safe=False)
    assert [row[COLUMN[n]] for n in ("rider_torque_nm", "roll_rad", "roll_rate_rad_s", "speed_m_s")] == [None] * 4
    failed = telemetry_row(None, 0.0, 0.0, -0.25, safe=True)
    assert len(failed) == N_FIELDS and failed[COLUMN["safe_state"]] == 1.0 and failed[COLUMN["assist_torque_nm"]] == -0.25
    assert all(v is None for name, v in zip(FIELDS, failed) if name not in ("safe_state", "assist_torque_nm"))
