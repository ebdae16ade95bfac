"""The one settings object of the server (pydantic-settings; environment prefix POWERSTEER_).

Every field can be given as an environment variable, e.g. POWERSTEER_BACKEND=can,
POWERSTEER_TOKEN=…, POWERSTEER_HEARTBEAT_TIMEOUT_S=0.5; the CLI builds one from its options.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from controller.assist import DEFAULT_OMEGA_C_HZ
from controller.limiter import SAFE_RAMP_MAX_S, TORQUE_LIMIT_CEILING_NM
from server.api.names import ModeName, SpringName


class Settings(BaseSettings):
    """Server, loop, backend and safety settings (SI units as named)."""

    model_config = SettingsConfigDict(env_prefix="POWERSTEER_", extra="forbid", validate_default=True)

    host: str = Field("127.0.0.1", description="Address the REST server binds to; anything but loopback makes a token mandatory.")
    port: int = Field(8000, ge=0, le=65535, description="REST port (0 = ephemeral).")
    viser_port: int | None = Field(8080, ge=0, le=65535, description="Port of the live 3-D view; None/0 = no view.")
    estop_port: int | None = Field(8001, ge=0, le=65535, description="Port of the e-stop port: POST /api/estop served by a process of its own beside the loop, not through this server (server/api/estop_port.py); 0 = ephemeral, None = none (e-stops through the REST port only).")
    backend: str = Field("sim", pattern=r"^(sim|can|[A-Za-z_][\w.]*:[A-Za-z_]\w*)$",
                         description='Hardware backend: "sim" (the simulated bike), "can" (the bike over CAN), or a '
                                     '"module:Class" BikeIO (a plug-in, or the stand-ins of the tests).')
    can_interface: str = Field("socketcan", description="python-can interface (socketcan, virtual, pcan, …).")
    can_channel: str = Field("can0", description="python-can channel.")
    can_bitrate: int = Field(1_000_000, gt=0, description="CAN bitrate, bit/s.")
    backend_options: dict[str, Any] = Field(default_factory=dict, description="Extra keyword options for the backend constructor.")
    token: str | None = Field(None, description="Bearer token for writes (POST/PATCH/PUT/DELETE). Generated and printed when one is mandatory (bound off loopback, or real hardware: the CAN backend, or any backend whose class does not declare itself simulated) and unset.")
    allowed_hosts: list[str] = Field(default_factory=list, description="Further names this server answers to (Host header), besides loopback, the bind address and this machine's name; every other Host is refused (DNS rebinding).")
    allowed_origins: list[str] = Field(default_factory=list, description='Further origins ("http://host:port") whose pages may write and open the live view; by default only the server\'s own.')
    data_dir: Path = Field(Path("data"), description="Where recordings and reproductions are written.")
    sample_hz: float = Field(1000.0, ge=100.0, le=10_000.0, description="Controller rate, Hz.")
    free_run: bool = Field(False, description="Sim backend only: run as fast as possible instead of in real time.")
    heartbeat_timeout_s: float | None = Field(None, gt=0.0, description="Client heartbeat lapse → safe state, s; None = no heartbeat required.")
    watchdog_s: float | None = Field(0.1, gt=0.0, description="A gap between loop ticks longer than this → safe state, s; None = off (hardware backends only: sim time stands still in a stall).")
    torque_limit_nm: float = Field(5.0, gt=0.0, le=TORQUE_LIMIT_CEILING_NM, description="Initial |T_M| limit, N·m.")
    torque_slew_nm_per_s: float = Field(200.0, gt=0.0, le=1e5, description="Initial T_M slew-rate limit, N·m/s.")
    safe_ramp_s: float = Field(0.05, gt=0.0, le=SAFE_RAMP_MAX_S, description="In the safe state T_M reaches 0 within this time, s.")
    omega_c_hz: float = Field(DEFAULT_OMEGA_C_HZ, ge=0.5, le=200.0, description="Initial Q-filter cut-off, Hz (the robust default tuning of controller.assist).")
    spring: SpringName = Field("B", description="Spring set the controller's model assumes.")
    assist_mode: ModeName = Field(
        "dob",
        description=(
            "Initial assist law: the DOB with the default tuning of controller.assist, the one the robust analysis "
            "proves stable over the bike's envelope (README, 'The DOB on the ground': it renders the loaded bar, "
            "so it barely assists; a lighter target is one PATCH away, and the guard says where it fails)."
        ),
    )
    proportional_gain: float = Field(1.0, ge=0.0, le=20.0, description="Initial K_p of the proportional laws.")
    telemetry_capacity: int = Field(1 << 17, ge=1024, le=1 << 24, description="Rows kept in the loop's shared telemetry ring (131 s at 1 kHz): how far behind the recorders and the view may fall before rows are lost.")
    rt_priority: int | None = Field(50, ge=1, le=99, description="SCHED_FIFO priority of the loop process where the OS permits it (CAP_SYS_NICE or an rtprio limit; refused: an event, and normal scheduling); None = normal scheduling. Dropped while the simulated bike free-runs.")
    loop_cpu: int | None = Field(None, ge=0, le=1023, description="Pin the loop process to this CPU (None = any).")
    lock_memory: bool = Field(True, description="mlockall() in the loop process where permitted, so no page fault stalls a tick.")
    loop_gc: Literal["freeze", "off", "on"] = Field("freeze", description='The loop process\'s garbage collector: "freeze" its start-up heap (young generations still collected), "off" after start-up, or "on" (Python\'s default).')
    loop_spin_us: float = Field(200.0, ge=0.0, le=10_000.0, description="The loop busy-waits this long before each clock deadline instead of sleeping, µs (benchmarks/loop_under_load.py).")
    supervisor_ramp_s: float = Field(0.09, ge=0.02, le=10.0, description="While the server has not spoken to the loop for this long, the loop ramps its assist to zero (unlatched), s; the server sends a heartbeat every 10 ms.")
    supervisor_latch_s: float = Field(1.0, ge=0.02, le=60.0, description="A server silent this long hangs: the loop latches the safe state (cause supervisor), s.")
    sensor_gap_hold_s: float = Field(0.004, ge=0.0, le=1.0, description="A sensor gap up to this long only holds the assist torque, s (controller.loop.SensorGapPolicy).")
    sensor_gap_latch_s: float = Field(0.020, ge=0.0, le=1.0, description="A sensor gap up to this long ramps the assist towards zero without latching; longer latches the safe state (cause stale), s.")
    sim_workers: int | None = Field(None, ge=0, le=64, description="Worker processes for simulated experiments and sweeps (default: one per CPU; 0: every experiment runs on the live loop).")
    guard_workers: int = Field(1, ge=0, le=4, description="Worker processes of the stability guard (0: judge changes in the server process, holding its interpreter lock ≈ 0.1–0.5 s per change).")
    blas_threads: int = Field(1, ge=1, le=64, description="Threads OpenBLAS/MKL may use in the server process. The matrices here are at most ~40×40, where extra BLAS threads only spin-wait after each call: with the default pool a PATCH /api/config cost 34 ms of CPU instead of 7 ms.")
    gc_freeze: bool = Field(True, description="gc.freeze() once the server has started, so the collector never walks its start-up heap (a full collection of the server stalled it 110 ms: longer than the loop's supervisor timeout).")
    start_in_safe_state: bool = Field(False, description="Start latched in the safe state (needs POST /api/reset). Real hardware (the CAN backend, or any backend whose class does not declare itself simulated: hwio.base.BackendCapabilities) always starts latched: the assist begins only when the operator resets.")
    capture_seconds: float = Field(10.0, gt=0.0, le=120.0, description="Triggered capture: seconds of history kept in memory before a trigger, s.")
    capture_post_s: float = Field(1.0, ge=0.0, le=5.0, description="Triggered capture: seconds recorded after the trigger, s.")
    captures_enabled: bool = Field(True, description="Keep the triggered capture buffer running (saves into data_dir/captures/).")
