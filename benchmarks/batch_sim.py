"""Batch simulation (issue 7, item 3): a 50 s condition-3 run, free-running, through the live loop code,
against python-control's `input_output_response` on the same plant, friction and rider.

    python benchmarks/batch_sim.py [--smoke] [--out FILE] [--duration-s 50] [--repeat 3] [--eps 0.01]
                                   [--runs RK45,LSODA,Radau,rider:RK45,...] [--no-variant]

**powersteer** (what is timed): the real loop process (`server.loop.client.LoopClient`, free-running,
normal scheduling) on a fresh `SimBike` set up as condition 3 (`controller.conditions.named_condition("3")`: 10 kg front-seat load,
DOB at the server default ω_c = 8 Hz, the calibrated alternating-30° rider; server default limiter
|T_M| ≤ 5 N·m, 200 N·m/s), every tick in its shared telemetry ring. Timed: from `LoopClient.start()`
returning (the process started, the backend open) until the ring holds the row at sim time
`duration_s`, as ticks per second of the ticks in that span (polled every ms); × real time = that rate /
sample_hz, the median of --repeat runs (all are reported). Starting the process (its imports, the
stability analysis) is not timed, as
building the nlsys is not timed below. This is a fresh bike with the law on from the first tick, not
the experiment engine's protocol (1.5 s hold with the assist off, law on 0.4 s before the rider
starts), which needs paced request round trips.

**python-control** (what it is compared with): one continuous-time `control.nlsys` of the same rig and
controller, run by `control.input_output_response` over the same 1 kHz grid t_k = k·1 ms, 0 … duration_s,
from the same initial state (at rest, every state 0):

    states   θ_H, ω_H, θ_M, ω_M (eqs (1)-(2), sim parameters), δ (tyre twist), x_c (24: the controller)
    plant    J_H·ω̇_H = T_H + k(θ_M − θ_H) − C_H·ω_H − f_H·tanh(ω_H/ε) − k_t·δ
             J_M·ω̇_M = T_M − k(θ_M − θ_H) − C_M·ω_M − f_M·tanh(ω_M/ε)
             δ̇ = ω_H, except 0 while |δ| is at T_scrub/k_t and ω_H pushes it further (the sim's
             elasto-plastic patch); no lean torque and no roll (standstill, upright: both are 0 in the sim)
    friction regularised Coulomb f·tanh(ω/ε), ε = --eps (default 0.01 rad/s) — the sim's Karnopp stick
             (window 1e-5 rad/s, stiction ratio 1) is not an ODE
    control  the continuous DOB design `controller_state_space(config, discrete=False)` (what the discrete
             loop approximates: Tustin/prewarped for θ_H, ZOH for T_M), fed the true θ_H and the applied
             T_M; T_M = sat(law, ±max_abs_nm) — magnitude only, no slew limit (the run reports how often
             the slew limit was active in the sim: never, in condition 3)
    rider    input T_H (the issue's setup): U = the true rider torque T_H(t_k) the sim applied at each tick
             of the powersteer run (`SimTruth.rider_torque_nm` of an untimed, bit-identical replay; the
             sensor column would add the 0.5 N·m offset and 0.02 N·m noise), linearly interpolated between
             ticks by python-control. Open loop, this input cannot correct a drift of θ_H (the bar has no
             centring of its own), so "rider:" runs put the sim's rider impedance
             T_H = sat(K(θ_ref − θ_H) + B(ω_ref − ω_H), ±T_max) inside the model, driven by the rider's aim
             θ_ref, ω_ref on the same grid: the same work as the sim, whose trajectories can agree.
    solver   `solve_ivp_method` per --runs: RK45 (python-control's default), LSODA, Radau; default
             tolerances (rtol 1e-3, atol 1e-6); "rider:RK45:max_step=0.001" = RK45 limited to the 1 ms grid

Compared at every t_k: θ_H (the sim's true angle, not the quantised encoder), the applied T_M and T_H;
RMS and max over the whole run and the first 5 s. Ratio = python-control wall / powersteer wall, same
span, same input. In this sim the DOB at 8 Hz can limit-cycle against the sticking tyre patch (README
"open findings"), so a stable variant (target_inertia_kgm2 = 0.2, stable against that contact) is run
and compared too; the genuine condition-3 figures are the headline.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # `python benchmarks/batch_sim.py` from anywhere

from benchmarks.common import Bar, finish, now_utc, parser
from controller.assist import AssistConfig, controller_state_space
from controller.conditions import named_condition
from controller.limiter import LimiterConfig
from controller.loop import LoopCore, TickInputs
from controller.telemetry import FIELDS
from hwio.sim import SimBike, SimConfig, apply_knobs
from server.loop.changes import build_config
from server.loop.client import LoopClient
from server.loop.process import LoopOptions
from hwio.batch import RunSpec, Segment, run as batch_run

NAME = "batch_sim"
BAR_X_REALTIME = 200.0
BAR_SPEED_RATIO = 20.0
EARLY_S = 5.0
"""The 'first few seconds' of the error figures, s."""
COL = {name: i for i, name in enumerate(FIELDS)}


@dataclass(frozen=True)
class Case:
    """One simulated setup: the bike, the controller and the limiter."""

    key: str
    label: str
    sim_knobs: dict[str, Any]
    config: AssistConfig
    limits: LimiterConfig


def condition3_case(duration_s: float, variant: str | None = None) -> Case:
    """Condition 3 as controller.conditions defines it, on the server's default controller and limiter.

    variant None: the genuine condition (DOB, target handlebar J_R = 0.022 kg·m²);
    "target_0.2": the felt handlebar at 0.2 kg·m², where the DOB is stable against the stuck tyre.
    """
    spec = named_condition("3", duration_s=duration_s, omega_c_hz=AssistConfig().omega_c_hz)  # the server default
    cfg, lim = build_config(AssistConfig(), LimiterConfig(), spec.config_changes())
    label = spec.label
    key = "condition3"
    if variant == "target_0.2":
        cfg, lim = build_config(cfg, lim, {"target_inertia_kgm2": 0.2})
        label += ", target handlebar 0.2 kg·m² (stable variant)"
        key = "condition3_target_0.2"
    elif variant is not None:
        raise ValueError(f"unknown variant {variant!r}")
    return Case(key, label, spec.sim_changes(), cfg, lim)


# --- powersteer: the live loop, free-running ------------------------------------------------------------


def _process_cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far, s (from /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_powersteer(case: Case, duration_s: float, timeout_s: float = 900.0) -> dict[str, Any]:
    """The timed run: the loop process free-running on a fresh SimBike, until its ring holds sim time duration_s."""
    n_rows = int(round(duration_s * case.config.sample_hz)) + 1  # t = 0 … duration_s inclusive
    options = LoopOptions(backend="sim", backend_options=dict(case.sim_knobs), sample_hz=case.config.sample_hz, free_run=True)
    client = LoopClient(options, case.config, case.limits)
    client.start()
    try:
        ring = client.telemetry
        assert client.pid is not None
        start, first, cpu0 = time.perf_counter(), ring.count, _process_cpu_s(client.pid)
        deadline = start + timeout_s
        while ring.count < n_rows and time.perf_counter() < deadline:
            time.sleep(0.001)
        wall, ticks = time.perf_counter() - start, ring.count - first
        cpu = _process_cpu_s(client.pid) - cpu0  # what the loop process used: on a shared machine wall time also counts waiting
        cpu_load = os.getloadavg()[0]
        window = ring.since(0, max_rows=n_rows)
    finally:
        client.stop()
    if ticks <= 0 or window is None or window.first_index != 0 or len(window) < n_rows:
        raise RuntimeError(f"powersteer run did not reach {duration_s} s of sim time within {timeout_s} s")
    rows = window.array()
    per_tick = wall / ticks
    return {
        "wall_s": per_tick * n_rows,
        "cpu_s": cpu / ticks * n_rows,
        "ticks": n_rows,
        "timed_ticks": ticks,
        "x_real_time": 1.0 / (per_tick * case.config.sample_hz),
        "ticks_per_s": 1.0 / per_tick,
        "us_per_tick": 1e6 * per_tick,
        "load_avg_1m_at_end": cpu_load,
        "rows": rows,
        "safe_ticks": int(np.sum(rows[:, COL["safe_state"]] > 0.5)),
    }


def run_batch_engine(case: Case, duration_s: float, repeat: int, loop_rows: np.ndarray) -> dict[str, Any]:
    """The same case on the compiled batch engine (hwio.batch, what simulated experiments and sweeps
    run): median wall of `repeat` after one untimed warm-up; whether its rows equal the loop process's."""
    n_rows = int(round(duration_s * case.config.sample_hz)) + 1
    spec = RunSpec(sim=apply_knobs(SimConfig(), case.sim_knobs), config=case.config, limits=case.limits,
                   segments=(Segment(n_rows),))
    batch_run(spec)
    walls = []
    for _ in range(repeat):
        start = time.perf_counter()
        out = batch_run(spec)
        walls.append(time.perf_counter() - start)
    wall = sorted(walls)[len(walls) // 2]
    return {"wall_s": wall, "wall_s_each": walls, "x_real_time": duration_s / wall,
            "rows_identical_to_loop_process": bool(np.array_equal(out.rows, loop_rows[: out.rows.shape[0]], equal_nan=True))}


def replay_truth(case: Case, n_rows: int) -> dict[str, np.ndarray]:
    """The same run again, untimed, through LoopCore + SimBike exactly as the loop process ticks them, with the
    sim's true state recorded at every tick (the telemetry rows do not carry it). Deterministic: the
    caller checks that the rows equal the timed run's bit for bit."""
    bike = SimBike(**case.sim_knobs)
    core = LoopCore(case.config, case.limits)
    dt = 1.0 / case.config.sample_hz
    rows = np.empty((n_rows, len(FIELDS)))
    names = ("theta_h_rad", "omega_h_rad_s", "theta_m_rad", "omega_m_rad_s", "rider_torque_nm",
             "tyre_twist_rad", "motor_torque_nm")
    truth = {name: np.empty(n_rows) for name in names}
    for k in range(n_rows):
        sample = bike.read()
        true = bike.truth  # the state at t_k, before this tick's command is written
        for name in names:
            truth[name][k] = getattr(true, name)
        result = core.tick(sample, TickInputs(wall_t=0.0, dt_s=dt))
        bike.write(result.applied_nm)
        rows[k] = result.row
    truth["rows"] = rows
    return truth


# --- python-control: the same rig and controller as one nlsys -------------------------------------------


@dataclass(frozen=True)
class PlantModel:
    """The sim's parameters as the nlsys uses them (SI units, referred to the handlebar axis)."""

    jh: float
    ch: float
    fh: float
    jm: float
    cm: float
    fm: float
    k: float
    kt: float
    twist_max: float

    @staticmethod
    def from_sim(sim: SimConfig) -> PlantModel:
        from controller.params import TABLE_I_MOTOR

        ground = sim.ground
        if ground.speed_m_s != 0.0 or ground.static_roll_rad != 0.0 or sim.stiction_ratio != 1.0:
            raise ValueError("the nlsys models a bike at standstill, upright, without extra breakaway torque")
        bar, motor = sim.handlebar, TABLE_I_MOTOR
        scale = sim.dry_friction_scale
        kt = ground.tyre_torsional_stiffness_nm_per_rad
        return PlantModel(
            jh=bar.inertia_kgm2, ch=bar.viscous_nms_per_rad, fh=bar.coulomb_nm * scale,
            jm=motor.inertia_kgm2, cm=motor.viscous_nms_per_rad, fm=motor.coulomb_nm * scale,
            k=sim.stiffness_nm_per_rad, kt=kt, twist_max=ground.scrub_limit_nm(sim.mass_kg) / kt,
        )


N_PLANT = 5  # θ_H, ω_H, θ_M, ω_M, δ


def build_nlsys(case: Case, eps_rad_s: float, rider_inside: bool = False) -> Any:
    """The closed loop (plant + continuous DOB + magnitude saturation) as one python-control nlsys.

    Input T_H (N·m), or with `rider_inside` the rider's aim θ_ref (rad), ω_ref (rad/s) and the sim's
    rider impedance T_H = sat(K(θ_ref − θ_H) + B(ω_ref − ω_H), ±T_max) inside the model.
    Outputs θ_H (rad), T_M applied (N·m), T̂_H (N·m), T_M law (N·m), T_H (N·m).
    """
    import control

    sim = SimBike(**case.sim_knobs).sim_config
    plant = PlantModel.from_sim(sim)
    rider = sim.rider
    A, B, C, D = controller_state_space(case.config, discrete=False)  # inputs [θ_H, T_M, T_H sensor]
    if np.any(D[:, :2] != 0.0):
        raise ValueError("the continuous controller has feedthrough: the saturation loop would be algebraic")
    if np.any(B[:, 2] != 0.0) or np.any(D[:, 2] != 0.0):
        raise ValueError("this model feeds the controller no torque-sensor signal (the DOB law uses none)")
    b_theta, b_torque = B[:, 0].copy(), B[:, 1].copy()
    c_law, c_est = C[0].copy(), C[1].copy()
    limit = case.limits.max_abs_nm
    p = plant
    tanh = math.tanh
    k_r, b_r, max_r = rider.stiffness_nm_per_rad, rider.damping_nms_per_rad, rider.max_torque_nm

    def motor_torque(xc: np.ndarray) -> tuple[float, float]:
        law = float(c_law @ xc)
        return law, (limit if law > limit else (-limit if law < -limit else law))

    def rider_torque(x: np.ndarray, u: np.ndarray) -> float:
        if not rider_inside:
            return float(u[0])
        t_h = k_r * (float(u[0]) - float(x[0])) + b_r * (float(u[1]) - float(x[1]))
        return max_r if t_h > max_r else (-max_r if t_h < -max_r else t_h)

    def updfcn(t: float, x: np.ndarray, u: np.ndarray, params: dict[str, Any]) -> np.ndarray:
        th, wh, tm, wm, twist = (float(v) for v in x[:N_PLANT])
        xc = x[N_PLANT:]
        _, t_m = motor_torque(xc)
        spring = p.k * (tm - th)
        dwh = (rider_torque(x, u) + spring - p.ch * wh - p.fh * tanh(wh / eps_rad_s) - p.kt * twist) / p.jh
        dwm = (t_m - spring - p.cm * wm - p.fm * tanh(wm / eps_rad_s)) / p.jm
        sliding = (twist >= p.twist_max and wh > 0.0) or (twist <= -p.twist_max and wh < 0.0)
        dx = np.empty_like(x)
        dx[:N_PLANT] = (wh, dwh, wm, dwm, 0.0 if sliding else wh)
        dx[N_PLANT:] = A @ xc + b_theta * th + b_torque * t_m
        return dx

    def outfcn(t: float, x: np.ndarray, u: np.ndarray, params: dict[str, Any]) -> np.ndarray:
        xc = x[N_PLANT:]
        law, t_m = motor_torque(xc)
        return np.array([x[0], t_m, float(c_est @ xc), law, rider_torque(x, u)])

    states = ["theta_h", "omega_h", "theta_m", "omega_m", "tyre_twist"] + [f"xc{i}" for i in range(A.shape[0])]
    inputs = ["theta_ref", "omega_ref"] if rider_inside else ["T_H"]
    return control.nlsys(updfcn, outfcn, inputs=inputs, outputs=["theta_h", "T_M", "T_H_est", "T_M_law", "T_H"],
                         states=states, name="powersteer_cond3_rider" if rider_inside else "powersteer_cond3")


def rider_aim(case: Case, t: np.ndarray) -> np.ndarray:
    """(θ_ref, ω_ref) of the sim's rider at the grid times, shape (2, len(t)) (as hwio.rider.Rider aims)."""
    from hwio.rider import make_profile

    params = dict(case.sim_knobs.get("rider_params") or {})
    t0 = float(params.pop("t0_s", 0.0))
    profile = make_profile(case.sim_knobs["rider_profile"], params)
    aim = np.empty((2, len(t)))
    for i, tk in enumerate(t):
        tau = tk - t0
        aim[:, i] = profile(tau) if tau >= 0.0 else (profile(0.0)[0], 0.0)
    return aim


@dataclass(frozen=True)
class PcRun:
    """One python-control configuration: the rider as an input torque or inside, the solver and its options."""

    rider_inside: bool
    method: str
    options: tuple[tuple[str, Any], ...] = ()

    @property
    def label(self) -> str:
        opts = "".join(f", {k}={v:g}" for k, v in self.options)
        return f"{self.method}{opts}, {'rider impedance inside (input θ_ref, ω_ref)' if self.rider_inside else 'input T_H'}"


def parse_runs(text: str) -> list[PcRun]:
    """'RK45,LSODA,RK45:max_step=0.001,rider:RK45' → PcRun list ('rider:' = rider impedance inside)."""
    runs = []
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        inside = item.startswith("rider:")
        item = item.removeprefix("rider:")
        method, _, opts = item.partition(":")
        options = tuple((k, float(v)) for k, v in (o.split("=") for o in opts.split(";") if o))
        runs.append(PcRun(inside, method, options))
    return runs


def run_python_control(sys_: Any, t: np.ndarray, u: np.ndarray, run: PcRun) -> dict[str, Any]:
    """Time one input_output_response (only that call); the trajectories at the grid points."""
    import control

    x0 = np.zeros(sys_.nstates)
    calls = {"n": 0}
    rhs = sys_.updfcn

    def counting(t_: float, x: np.ndarray, u_: np.ndarray, params: dict[str, Any]) -> np.ndarray:
        calls["n"] += 1
        return rhs(t_, x, u_, params)

    sys_.updfcn = counting  # RHS evaluations, for the report (one increment per call)
    try:
        # CPU of this thread only: OpenBLAS's worker threads spin after each small matvec and would
        # inflate a process CPU time
        start, cpu_start = time.perf_counter(), time.thread_time()
        resp = control.input_output_response(sys_, t, u, x0, solve_ivp_method=run.method,
                                             solve_ivp_kwargs=dict(run.options), ignore_errors=True)
        wall, cpu = time.perf_counter() - start, time.thread_time() - cpu_start
    finally:
        sys_.updfcn = rhs
    y = np.asarray(resp.outputs)
    return {
        "run": run.label,
        "method": run.method,
        "rider_inside": run.rider_inside,
        "solve_ivp_kwargs": dict(run.options),
        "wall_s": wall,
        "cpu_s": cpu,
        "success": bool(resp.success),
        "message": resp.message,
        "rhs_calls": calls["n"],
        "us_per_rhs_call": 1e6 * wall / max(calls["n"], 1),
        "theta_h": y[0],
        "motor_torque": y[1],
        "rider_torque": y[4],
        "t": np.asarray(resp.time),
    }


def trajectory_errors(t: np.ndarray, ref: dict[str, np.ndarray], other: dict[str, np.ndarray]) -> dict[str, Any]:
    """RMS and max |error| of θ_H (deg), T_M and T_H (N·m), whole run and first EARLY_S seconds."""
    out: dict[str, Any] = {}
    n = min(len(t), len(other["theta_h"]))
    early = t[:n] <= EARLY_S
    for key, unit, scale in (("theta_h", "deg", 180.0 / math.pi), ("motor_torque", "nm", 1.0), ("rider_torque", "nm", 1.0)):
        a, b = ref[key][:n], other[key][:n]
        err = (b - a) * scale
        for span, mask in (("all", np.ones(n, bool)), (f"first_{EARLY_S:g}s", early)):
            e = err[mask]
            out[f"{key}_rms_{unit}_{span}"] = float(np.sqrt(np.mean(e * e))) if e.size else math.nan
            out[f"{key}_max_{unit}_{span}"] = float(np.max(np.abs(e))) if e.size else math.nan
        out[f"{key}_range_{unit}"] = [float(np.min(a) * scale), float(np.max(a) * scale)]
        out[f"{key}_range_{unit}_python_control"] = [float(np.min(b) * scale), float(np.max(b) * scale)]
    out["compared_points"] = int(n)
    return out


def compare_case(case: Case, duration_s: float, runs: list[PcRun], eps: float, repeat: int) -> dict[str, Any]:
    """powersteer (timed `repeat` times, the median counts) and each python-control configuration on one
    case; trajectories compared."""
    result: dict[str, Any] = {"case": case.key, "label": case.label}
    timed = [run_powersteer(case, duration_s) for _ in range(repeat)]
    if timed[0]["rows"][0, COL["safe_state"]] > 0.5:
        reason = ("the loop process started latched in the safe state (its stability guard refuses this configuration "
                  "at start-up), so the live loop runs it without assist: not compared")
        print(f"  [{case.key}] skipped: {reason}", flush=True)
        return {**result, "skipped": reason}
    if any(r["rows"].tobytes() != timed[0]["rows"].tobytes() for r in timed):
        raise RuntimeError("two free-running runs of the same case gave different rows")
    walls = sorted(r["wall_s"] for r in timed)
    ps = dict(timed[0])
    median_wall = walls[len(walls) // 2] if len(walls) % 2 else 0.5 * (walls[len(walls) // 2 - 1] + walls[len(walls) // 2])
    ps.update(wall_s=median_wall, wall_s_each=[r["wall_s"] for r in timed], x_real_time=duration_s / median_wall,
              ticks_per_s=ps["ticks"] / median_wall, us_per_tick=1e6 * median_wall / ps["ticks"],
              load_avg_1m_each=[r["load_avg_1m_at_end"] for r in timed], cpu_s_each=[r["cpu_s"] for r in timed],
              x_real_time_on_cpu_time=duration_s / sorted(r["cpu_s"] for r in timed)[len(timed) // 2])
    ps.pop("cpu_s")
    ps.pop("load_avg_1m_at_end")
    truth = replay_truth(case, ps["ticks"])
    identical = truth["rows"].tobytes() == ps["rows"].tobytes()
    if not identical:
        raise RuntimeError("the untimed replay differs from the timed run: the truth would not belong to it")
    rows = ps.pop("rows")
    result["batch_engine"] = engine = run_batch_engine(case, duration_s, max(repeat, 3), rows)
    print(f"  [{case.key}] batch engine: median {engine['wall_s']:.4f} s wall, {engine['x_real_time']:.0f}× real time, "
          f"rows identical to the loop process's: {engine['rows_identical_to_loop_process']}", flush=True)
    t = rows[:, COL["t_s"]]
    tm_ps = rows[:, COL["assist_torque_nm"]]
    slew_step = case.limits.max_slew_nm_per_s / case.config.sample_hz
    result["powersteer"] = {
        **ps,
        "replay_rows_bit_identical": identical,
        "motor_torque_at_limit_share": float(np.mean(np.abs(tm_ps) >= case.limits.max_abs_nm - 1e-9)),
        "motor_torque_slew_limited_share": float(np.mean(np.abs(np.diff(tm_ps)) >= slew_step - 1e-9)),
        "rider_torque_range_nm": [float(truth["rider_torque_nm"].min()), float(truth["rider_torque_nm"].max())],
    }
    print(f"  [{case.key}] powersteer: median {ps['wall_s']:.3f} s wall of {len(timed)} "
          f"({', '.join(f'{w:.3f}' for w in ps['wall_s_each'])}), {ps['x_real_time']:.1f}× real time "
          f"({ps['us_per_tick']:.1f} µs/tick; on CPU time {ps['x_real_time_on_cpu_time']:.1f}×), "
          f"replay bit-identical: {identical}", flush=True)
    ref = {"theta_h": truth["theta_h_rad"], "motor_torque": tm_ps, "rider_torque": truth["rider_torque_nm"]}
    inputs = {False: truth["rider_torque_nm"], True: rider_aim(case, t)}
    models = {inside: build_nlsys(case, eps, inside) for inside in {r.rider_inside for r in runs}}
    result["python_control"] = []
    for run in runs:
        pc = run_python_control(models[run.rider_inside], t, inputs[run.rider_inside], run)
        errors = trajectory_errors(t, ref, pc)
        entry = {k: v for k, v in pc.items() if k not in ("theta_h", "motor_torque", "rider_torque", "t")}
        entry["errors_vs_powersteer"] = errors
        entry["ratio_vs_powersteer"] = pc["wall_s"] / ps["wall_s"]
        entry["ratio_vs_batch_engine"] = pc["wall_s"] / engine["wall_s"]
        # the same on CPU time (a shared machine slows both sides, not always alike)
        entry["ratio_vs_powersteer_cpu_time"] = pc["cpu_s"] / (duration_s / ps["x_real_time_on_cpu_time"])
        result["python_control"].append(entry)
        print(f"  [{case.key}] python-control {run.label}: {pc['wall_s']:.2f} s ({entry['ratio_vs_powersteer']:.2f}× the "
              f"powersteer wall; {entry['ratio_vs_powersteer_cpu_time']:.2f}× on CPU time), {pc['rhs_calls']} RHS calls; θ_H error RMS {errors['theta_h_rms_deg_all']:.3g}° "
              f"max {errors['theta_h_max_deg_all']:.3g}° (first {EARLY_S:g} s: {errors[f'theta_h_rms_deg_first_{EARLY_S:g}s']:.3g}° / "
              f"{errors[f'theta_h_max_deg_first_{EARLY_S:g}s']:.3g}°), T_M RMS {errors['motor_torque_rms_nm_all']:.3g} N·m", flush=True)
    return result


DEFAULT_RUNS = "RK45,LSODA,Radau,rider:RK45,rider:LSODA,rider:Radau,rider:RK45:max_step=0.001"


def main() -> int:
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=None, help="simulated span, s (default 50; --smoke 1)")
    ap.add_argument("--runs", default=DEFAULT_RUNS,
                    help="python-control runs, comma-separated: METHOD[:opt=v;opt=v]; prefix 'rider:' puts the rider "
                         f"impedance inside the model (default {DEFAULT_RUNS})")
    ap.add_argument("--eps", type=float, default=0.01, help="ε of the regularised friction f·tanh(ω/ε), rad/s")
    ap.add_argument("--no-variant", action="store_true", help="skip the stable variant (target handlebar 0.2 kg·m²)")
    ap.add_argument("--repeat", type=int, default=None, help="timed powersteer runs per case, median counts (default 3; --smoke 1)")
    args = ap.parse_args()
    started = now_utc()
    duration = args.duration_s if args.duration_s is not None else (1.0 if args.smoke else 50.0)
    runs = parse_runs(args.runs)
    repeat = max(1, args.repeat if args.repeat is not None else (1 if args.smoke else 3))
    if not runs or runs[0].rider_inside:
        raise SystemExit("the first python-control run must take T_H as its input (the issue's comparison)")
    load_before = os.getloadavg()

    cases = [condition3_case(duration)] + ([] if args.no_variant else [condition3_case(duration, "target_0.2")])
    results = []
    for case in cases:
        print(f"{case.label}: {duration:g} s", flush=True)
        results.append(compare_case(case, duration, runs, args.eps, repeat))
    main_res = results[0]
    if "skipped" in main_res:
        raise SystemExit(f"{main_res['label']}: {main_res['skipped']}")
    ps = main_res["powersteer"]
    pcs = main_res["python_control"]
    headline = pcs[0]  # the comparison: T_H as the input, the first solver listed (default RK45)
    err = headline["errors_vs_powersteer"]
    fastest = min(pcs, key=lambda r: r["wall_s"])
    # the same solver with the rider impedance inside the model, where the trajectories agree
    agreeing = next((r for r in pcs if r["rider_inside"] and r["method"] == headline["method"] and not r["solve_ivp_kwargs"]), None)
    e_tag = f"first_{EARLY_S:g}s"

    figures: dict[str, Any] = {
        "x_real_time": ps["x_real_time"],
        "x_real_time_on_cpu_time": ps["x_real_time_on_cpu_time"],
        "powersteer_wall_s": ps["wall_s"],
        "powersteer_ticks_per_s": ps["ticks_per_s"],
        "powersteer_us_per_tick": ps["us_per_tick"],
        "python_control_wall_s": {r["run"]: r["wall_s"] for r in pcs},
        "speed_ratio_vs_python_control": headline["ratio_vs_powersteer"],
        "speed_ratio_vs_python_control_cpu_time": headline["ratio_vs_powersteer_cpu_time"],
        "speed_ratio_run": headline["run"],
        "speed_ratio_min_over_runs": fastest["ratio_vs_powersteer"],
        "theta_h_error_rms_deg": err["theta_h_rms_deg_all"],
        "theta_h_error_max_deg": err["theta_h_max_deg_all"],
        f"theta_h_error_rms_deg_{e_tag}": err[f"theta_h_rms_deg_{e_tag}"],
        f"theta_h_error_max_deg_{e_tag}": err[f"theta_h_max_deg_{e_tag}"],
        "motor_torque_error_rms_nm": err["motor_torque_rms_nm_all"],
        "motor_torque_error_max_nm": err["motor_torque_max_nm_all"],
        "rider_inside": None if agreeing is None else {
            "run": agreeing["run"],
            "speed_ratio_vs_python_control": agreeing["ratio_vs_powersteer"],
            "speed_ratio_vs_python_control_cpu_time": agreeing["ratio_vs_powersteer_cpu_time"],
            "theta_h_error_rms_deg": agreeing["errors_vs_powersteer"]["theta_h_rms_deg_all"],
            "theta_h_error_max_deg": agreeing["errors_vs_powersteer"]["theta_h_max_deg_all"],
            f"theta_h_error_rms_deg_{e_tag}": agreeing["errors_vs_powersteer"][f"theta_h_rms_deg_{e_tag}"],
            f"theta_h_error_max_deg_{e_tag}": agreeing["errors_vs_powersteer"][f"theta_h_max_deg_{e_tag}"],
            "motor_torque_error_rms_nm": agreeing["errors_vs_powersteer"]["motor_torque_rms_nm_all"],
            "motor_torque_error_max_nm": agreeing["errors_vs_powersteer"]["motor_torque_max_nm_all"],
        },
        "cases": results,
        "load_avg_before": list(load_before),
        "load_avg_after": list(os.getloadavg()),
    }
    engine = results[0]["batch_engine"]
    figures["batch_engine"] = engine
    figures["speed_ratio_vs_python_control_batch_engine"] = headline["ratio_vs_batch_engine"]
    bars = [
        Bar(f"× real time ({duration:g} s condition 3, batch engine)", engine["x_real_time"], BAR_X_REALTIME, ">=", "×"),
        Bar(f"speed ratio vs python-control ({headline['run']}), batch engine", headline["ratio_vs_batch_engine"],
            BAR_SPEED_RATIO, ">=", "×"),
        Bar(f"× real time ({duration:g} s condition 3, loop process free-run)", ps["x_real_time"], BAR_X_REALTIME, ">=", "×"),
        Bar(f"speed ratio vs python-control ({headline['run']})", headline["ratio_vs_powersteer"], BAR_SPEED_RATIO, ">=", "×"),
    ]
    if agreeing is not None:
        bars.append(Bar(f"speed ratio vs python-control ({agreeing['run']})", agreeing["ratio_vs_powersteer"],
                        BAR_SPEED_RATIO, ">=", "×"))
    n_ctrl = build_nlsys(cases[0], args.eps).nstates - N_PLANT
    notes = [
        f"python-control model: one nlsys, {N_PLANT} plant states (θ_H, ω_H, θ_M, ω_M, tyre twist) + {n_ctrl} controller "
        f"states; friction f·tanh(ω/ε), ε = {args.eps:g} rad/s; continuous DOB design; |T_M| ≤ {cases[0].limits.max_abs_nm:g} N·m "
        "(no slew limit); default solve_ivp tolerances; input linearly interpolated on the 1 ms grid",
        f"{BAR_X_REALTIME:g}× real time means ≤ {1e6 / (BAR_X_REALTIME * cases[0].config.sample_hz):.1f} µs per 1 kHz tick for "
        "everything (10 sim substeps with the rider, the controller, the limiter, the loop process's bookkeeping and telemetry row): "
        "measured here: powersteer_us_per_tick (wall) and x_real_time_on_cpu_time (the loop process's CPU)",
        "input T_H runs: open loop, the bar has no centring, so modelling differences integrate into a drift of θ_H; "
        "the 'rider impedance inside' runs are the comparison where trajectories can agree",
    ]
    for res in results:
        for r in res.get("python_control", []):
            e = r["errors_vs_powersteer"]
            notes.append(
                f"{res['case']} / {r['run']}: {r['wall_s']:.2f} s = {r['ratio_vs_powersteer']:.2f}× powersteer's "
                f"{res['powersteer']['wall_s']:.2f} s; θ_H error RMS {e['theta_h_rms_deg_all']:.3g}° / max {e['theta_h_max_deg_all']:.3g}° "
                f"(first {EARLY_S:g} s {e[f'theta_h_rms_deg_{e_tag}']:.3g}° / {e[f'theta_h_max_deg_{e_tag}']:.3g}°), "
                f"T_M RMS {e['motor_torque_rms_nm_all']:.3g} / max {e['motor_torque_max_nm_all']:.3g} N·m")
    parameters = {"duration_s": duration, "runs": [r.label for r in runs], "eps_rad_s": args.eps, "early_s": EARLY_S,
                  "cases": [c.key for c in cases], "bars": {"x_real_time": BAR_X_REALTIME, "speed_ratio": BAR_SPEED_RATIO}}
    finish(NAME, args, parameters, figures, bars, notes, started)
    return 0


if __name__ == "__main__":
    sys.exit(main())
