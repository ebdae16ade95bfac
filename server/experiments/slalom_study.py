"""The slalom over speed and load: what the toddler adds to the rider's torque, and what each law removes.

    python -m server.experiments.slalom_study [--speeds 2 3 4 5 6] [--loads 5 10 15]

For each speed and load, four bikes through the batch engine (each a pure function of its spec, the
same rows as `POST /api/experiments` with a custom slalom condition): the empty seat with the
assist off, the loaded seat with the assist off, the loaded bike with the bicycle law and no
torque sensor (`torque_sensor: false`: the rider-torque metrics from the simulation's truth), and
the torque-sensor law K_p = 1. "removed" is the share of the toddler's extra rider-torque RMS
(loaded off − unloaded off) the law takes away; "roll ×" is the law's roll RMS over the worse of
the two unassisted bikes'. Prints a markdown table (the README's).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any

from controller.assist import AssistConfig
from controller.conditions import SLALOM_CONE_SPACING_M, SLALOM_CONES, SLALOM_FIRST_CONE_M, custom_condition
from controller.limiter import LimiterConfig
from server.experiments.offline import resolve, run_condition


@dataclass(frozen=True)
class SlalomResult:
    """One bike through the slalom: rider-torque RMS (N·m), roll RMS (deg), how it ended."""

    rider_torque_rms_nm: float
    roll_rms_deg: float
    safe_state_entered: bool
    rider_torque_source: str


def slalom(mass_kg: float, speed_m_s: float, assist_mode: str, torque_sensor: bool = True,
           base: AssistConfig | None = None, **law: Any) -> SlalomResult:
    """The slalom course at `speed_m_s` with `mass_kg` on the seat and `assist_mode` (batch engine)."""
    duration = round((SLALOM_FIRST_CONE_M + SLALOM_CONE_SPACING_M * SLALOM_CONES) / speed_m_s, 1)
    knobs: dict[str, Any] = {"ground": {"speed_m_s": speed_m_s}}
    if not torque_sensor:
        knobs["torque_sensor"] = False
    gain = law.pop("proportional_gain", None)
    spec = custom_condition(mass_kg=mass_kg, assist_mode=assist_mode, rider_profile="slalom", rider_params={},
                            duration_s=duration, sim_knobs=knobs, law=law or None, proportional_gain=gain)
    summary = run_condition(resolve(spec, base or AssistConfig(), LimiterConfig()), keep_rows=False).summary
    return SlalomResult(summary["rider_torque_nm"]["rms"], summary["roll_rms_deg"], bool(summary["safe_state_entered"]),
                        summary["rider_torque_source"])


def removed(unloaded: SlalomResult, loaded: SlalomResult, law: SlalomResult) -> float:
    """Share of the toddler's extra rider-torque RMS the law removes (1 = the unloaded bike's torque)."""
    extra = loaded.rider_torque_rms_nm - unloaded.rider_torque_rms_nm
    return (loaded.rider_torque_rms_nm - law.rider_torque_rms_nm) / extra


def study_row(speed_m_s: float, mass_kg: float, **bicycle_law: float) -> dict[str, Any]:
    """The four bikes at one speed and load (the bicycle law with `bicycle_law`'s fields), and the two
    laws' shares removed and roll ratios."""
    unloaded = slalom(0.0, speed_m_s, "off")
    loaded = slalom(mass_kg, speed_m_s, "off")
    bicycle = slalom(mass_kg, speed_m_s, "bicycle", torque_sensor=False, base=None, **bicycle_law)
    sensor = slalom(mass_kg, speed_m_s, "proportional", proportional_gain=1.0)
    worse_roll = max(unloaded.roll_rms_deg, loaded.roll_rms_deg)
    return {"speed_m_s": speed_m_s, "mass_kg": mass_kg, "unloaded": unloaded, "loaded": loaded, "bicycle": bicycle,
            "sensor": sensor, "bicycle_removed": removed(unloaded, loaded, bicycle),
            "sensor_removed": removed(unloaded, loaded, sensor), "bicycle_roll_ratio": bicycle.roll_rms_deg / worse_roll,
            "sensor_roll_ratio": sensor.roll_rms_deg / worse_roll}


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| speed m/s | load kg | unloaded off | loaded off | bicycle law, no sensor | removed | roll × | torque sensor K_p 1 | removed | roll × |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        def cell(res: SlalomResult) -> str:
            return f"{res.rider_torque_rms_nm:.2f}" + (" (safe state)" if res.safe_state_entered else "")
        lines.append(f"| {r['speed_m_s']:g} | {r['mass_kg']:g} | {cell(r['unloaded'])} | {cell(r['loaded'])} | "
                     f"{cell(r['bicycle'])} | {100 * r['bicycle_removed']:.0f} % | {r['bicycle_roll_ratio']:.2f} | "
                     f"{cell(r['sensor'])} | {100 * r['sensor_removed']:.0f} % | {r['sensor_roll_ratio']:.2f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speeds", type=float, nargs="+", default=[2.0, 3.0, 4.0, 5.0, 6.0])
    ap.add_argument("--loads", type=float, nargs="+", default=[5.0, 10.0, 15.0])
    ap.add_argument("--law", action="append", default=[], metavar="FIELD=VALUE",
                    help="a bicycle-law field for the sensorless row, e.g. bicycle_low_gain=2 (repeatable)")
    args = ap.parse_args()
    law = {k: float(v) for k, v in (item.split("=", 1) for item in args.law)}
    rows = [study_row(v, m, **law) for v in args.speeds for m in args.loads]
    print(markdown(rows))


if __name__ == "__main__":
    main()
