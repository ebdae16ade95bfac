"""server/experiments/slalom_study: the README's slalom table, one point of it (batch engine)."""

from __future__ import annotations

from server.experiments.offline import TRUE_RIDER_TORQUE_SOURCE
from server.experiments.slalom_study import markdown, removed, study_row


def test_one_point_of_the_slalom_study() -> None:
    row = study_row(3.0, 10.0)
    unloaded, loaded, bicycle = row["unloaded"], row["loaded"], row["bicycle"]
    assert loaded.rider_torque_rms_nm > unloaded.rider_torque_rms_nm  # the toddler makes the bar heavier
    assert bicycle.rider_torque_source == TRUE_RIDER_TORQUE_SOURCE and row["sensor"].rider_torque_source == "torque sensor"
    assert row["bicycle_removed"] == removed(unloaded, loaded, bicycle)
    assert bicycle.rider_torque_rms_nm < loaded.rider_torque_rms_nm and not bicycle.safe_state_entered
    table = markdown([row]).splitlines()
    assert len(table) == 3 and table[2].startswith("| 3 | 10 |")
