"""A stand-in for the loop client (web.controls.ViewSource: what the view is given), for unit tests of web/.

A thread writes a `TelemetryRing` at `sample_hz` (in batches every 10 ms) with a swept
sinusoid for θ_H; config changes are guarded with the real `controller.analysis.stability`.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import replace
from typing import Any

from controller.analysis import discrete_stability
from controller.assist import AssistConfig
from controller.telemetry import FIELDS, TelemetryRing


class FakeRefused(Exception):
    """Same shape as the server's refusals (server.errors.Refused): `.detail`."""

    def __init__(self, detail: Any) -> None:
        super().__init__(str(detail))
        self.detail = detail


class FakeSource:
    """The ViewSource surface; all return plain dicts."""

    def __init__(self, sample_hz: float = 1000.0) -> None:
        self.telemetry = TelemetryRing(int(sample_hz * 120))
        self._config: dict[str, Any] = {
            "omega_c_hz": 8.0,
            "spring": "B",
            "assist_mode": "dob",
            "proportional_gain": 1.0,
            "torque_limit_nm": 5.0,
            "torque_slew_nm_per_s": 200.0,
            "sample_hz": sample_hz,
        }
        self._sim: dict[str, Any] = {"mass_kg": 10.0, "rider_profile": "sine"}
        self._safe_cause: str | None = None
        self._events: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fake-loop", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        dt = 1.0 / self._config["sample_hz"]
        k = 0
        t0 = time.perf_counter()
        while not self._stop.is_set():
            due = int((time.perf_counter() - t0) / dt)
            while k < due:
                t = k * dt
                safe = self._safe_cause is not None
                th = 0.0 if safe else 0.3 * math.sin(2 * math.pi * 0.5 * t)
                tr = 1.5 * math.cos(2 * math.pi * 0.5 * t)
                ta = 0.0 if safe else 0.8 * tr
                row = {"t_s": t, "theta_h_rad": th, "theta_m_rad": th * 1.01, "rider_torque_nm": tr,
                       "rider_torque_est_nm": tr * 0.97, "assist_cmd_nm": ta, "assist_torque_nm": ta,
                       "roll_rad": 0.05 * math.sin(t), "roll_rate_rad_s": 0.05 * math.cos(t), "speed_m_s": 0.0,
                       "safe_state": 1.0 if safe else 0.0}
                self.telemetry.append(tuple(row.get(name) for name in FIELDS))  # by name: any layout of FIELDS
                k += 1
            time.sleep(0.01)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)

    def config_snapshot(self) -> dict[str, Any]:
        with self._lock:
            return dict(self._config)

    def sim_snapshot(self) -> dict[str, Any] | None:
        with self._lock:
            return dict(self._sim)

    def status_snapshot(self) -> dict[str, Any]:
        return {
            "backend": "sim",
            "sample_hz": self._config["sample_hz"],
            "overruns": 0,
            "timing": {"recent": {"rate_hz": 1000.0, "overruns": 0}},
            "safety": {
                "safe_state": self._safe_cause is not None,
                "cause": "estop" if self._safe_cause is not None else None,
                "detail": self._safe_cause or "",
            },
            "events": list(self._events),
        }

    def _config_of(self, new: dict[str, Any]) -> AssistConfig:
        try:
            return replace(
                AssistConfig(omega_c_hz=float(new["omega_c_hz"]), mode=new["assist_mode"]).with_spring(new["spring"]),
                proportional_gain=float(new["proportional_gain"]),
            )
        except ValueError as exc:
            raise FakeRefused(str(exc)) from None

    def preview_change(self, changes: dict[str, Any]) -> tuple[AssistConfig, Any]:
        cfg = self._config_of({**self._config, **changes})
        report = discrete_stability(cfg)

        class Verdict:
            stable = report.stable

            @staticmethod
            def describe() -> str:
                return f"free handlebar pole {report.least_stable}"

        return cfg, Verdict()

    def request_config_change(self, changes: dict[str, Any], force: bool = False, who: str = "request") -> dict[str, Any]:
        with self._lock:
            new = {**self._config, **changes}
            cfg = self._config_of(new)
            report = discrete_stability(cfg)
            if not report.stable and not force:
                raise FakeRefused(
                    {
                        "message": "change refused: closed loop would be unstable",
                        "least_stable_pole": list(report.least_stable),
                    },
                )
            self._config = new
            self._events.append({"t": time.time(), "kind": "config_changed", "cause": "request", "detail": str(changes)})
            return dict(new)

    def request_sim_change(self, changes: dict[str, Any], who: str = "request") -> dict[str, Any]:
        with self._lock:
            self._sim.update(changes)
            return dict(self._sim)

    def estop(self, cause: str = "estop") -> dict[str, Any]:
        self._safe_cause = cause
        self._events.append({"t": time.time(), "kind": "safe_state", "cause": "estop", "detail": cause})
        return self.status_snapshot()["safety"]

    def reset(self, who: str = "operator") -> dict[str, Any]:
        self._safe_cause = None
        self._events.append({"t": time.time(), "kind": "reset", "cause": who, "detail": ""})
        return self.status_snapshot()["safety"]
