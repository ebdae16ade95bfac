"""The steering-torque estimator, eqs (3)/(6), and the assist laws, stepped once per tick.

Estimator (runs in every mode, so T̂_H can always be compared with the torque sensor):

    T̂_H = Q·G_H⁻¹·(θ_H − G_M·T_M) = Q·P_H·θ_H − Q·(k/P_M)·(k·θ_H + T_M)

(since G_H⁻¹ = Δ/P_M = P_H − k²/P_M and G_H⁻¹·G_M = k/P_M); each term is a proper
cascade of scaled sections. Laws (`AssistMode`):

    off                      T_M = 0
    proportional             T_M = K_p·T_H          (torque sensor; the paper's Section III)
    proportional_estimated   T_M = K_p·T̂_H
    dob                      T_M = (1 − Q)⁻¹·(T̂_H − Q·G_R⁻¹·θ_H)     (eq (7), MODEL_NOTES 3)

The DOB law is run in its implementable form T_M = Q·T_M + T̂_H − Q·G_R⁻¹·θ_H, where the
Q·T_M term is fed the torque actually applied after the limiter (so saturation cannot wind
the (1 − Q)⁻¹ integrator up). Blocks fed by T_M are ZOH-discretised and have no
feedthrough, so a tick needs no algebraic-loop solve and adds no delay.

All five blocks run in every mode, so a mode switch finds every state consistent; a change
of ω_c or spring retunes each section keeping its physical state (see `sections`).
Loop contract per tick: `compute(θ_H, T_H_sensor)` → limiter → `commit(T_M_applied)`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np

from controller.models import motor_section
from controller.params import PlantParams, SpringType, SPRING_STIFFNESS_NM_PER_RAD, default_params
from controller.qfilter import QFilter, QVariant
from controller.sections import DiscretizationMethod, Matrix, SectionCascade, SectionCoefficients, SectionSpec


class AssistMode(str, Enum):
    OFF = "off"
    PROPORTIONAL = "proportional"
    PROPORTIONAL_ESTIMATED = "proportional_estimated"
    DOB = "dob"


SAMPLE_HZ_MIN = 100.0
SAMPLE_HZ_MAX = 10_000.0


@dataclass(frozen=True)
class AssistConfig:
    """Everything that defines the controller.

    Attributes:
        plant: the model the estimator and the DOB use (J_H etc. of the nominal load).
        omega_c_hz: cut-off of Q(s), Hz (ω_c = 2π·f_c).
        mode: the assist law.
        proportional_gain: K_p of the proportional laws, dimensionless (N·m of assist per N·m of rider torque).
        q_variant: Butterworth damping (default) or the paper's printed 1.8748.
        sample_hz: controller rate, Hz (the paper: 1 kHz).
        discretization: method for blocks fed by sampled angles ("bilinear" = Tustin, or "zoh").
    """

    plant: PlantParams = field(default_factory=default_params)
    omega_c_hz: float = 8.0
    mode: AssistMode = AssistMode.DOB
    proportional_gain: float = 1.0
    q_variant: QVariant = QVariant.BUTTERWORTH
    sample_hz: float = 1000.0
    discretization: DiscretizationMethod = "bilinear"

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", AssistMode(self.mode))
        object.__setattr__(self, "q_variant", QVariant(self.q_variant))
        if not (math.isfinite(self.sample_hz) and SAMPLE_HZ_MIN <= self.sample_hz <= SAMPLE_HZ_MAX):
            raise ValueError(f"sample_hz must be within {SAMPLE_HZ_MIN}…{SAMPLE_HZ_MAX}, got {self.sample_hz!r}")
        QFilter(self.omega_c_hz, self.q_variant)  # validates the range
        if self.omega_c_hz > 0.45 * self.sample_hz:
            raise ValueError(
                f"omega_c_hz {self.omega_c_hz} Hz is too close to the Nyquist frequency of {self.sample_hz} Hz sampling"
            )
        if not (math.isfinite(self.proportional_gain) and 0.0 <= self.proportional_gain <= 20.0):
            raise ValueError(f"proportional_gain must be within 0…20, got {self.proportional_gain!r}")
        if self.discretization not in ("bilinear", "zoh"):
            raise ValueError(f"discretization must be 'bilinear' or 'zoh', got {self.discretization!r}")

    @property
    def dt_s(self) -> float:
        return 1.0 / self.sample_hz

    @property
    def q(self) -> QFilter:
        return QFilter(self.omega_c_hz, self.q_variant)

    @property
    def spring(self) -> str:
        """"A", "B", or "custom" when k matches neither spring set."""
        for spring, k in SPRING_STIFFNESS_NM_PER_RAD.items():
            if abs(k - self.plant.spring_stiffness_nm_per_rad) < 1e-9:
                return spring.value
        return "custom"

    def with_spring(self, spring: SpringType | str) -> "AssistConfig":
        return replace(self, plant=self.plant.with_spring(spring))


@dataclass(frozen=True)
class AssistOutput:
    """What one tick of the controller produced.

    Attributes:
        motor_torque_cmd_nm: the law's demand T_M before the safety limiter, N·m.
        rider_torque_est_nm: T̂_H, the estimated rider torque, N·m.
    """

    motor_torque_cmd_nm: float
    rider_torque_est_nm: float


@dataclass(frozen=True)
class PreparedConfig:
    """A configuration with its filters already discretised (see `AssistController.prepare`)."""

    config: AssistConfig
    coefficients: dict[str, list[SectionCoefficients]]


# Block names, the input each takes, and its sign in T̂_H.
_THETA, _TORQUE = 0, 1


def block_specs(config: AssistConfig) -> dict[str, list[SectionSpec]]:
    """The continuous sections of the five blocks for one configuration."""
    p, q = config.plant, config.q
    k = p.spring_stiffness_nm_per_rad
    bar, ideal = p.loaded, p.ideal
    return {
        # Q·P_H·θ_H
        "q_ph_theta": q.sections((bar.inertia_kgm2, bar.viscous_nms_per_rad, k)),
        # Q·(k/P_M)·k·θ_H
        "q_motor_theta": [*q.sections(), motor_section(p, gain=k)],
        # Q·(k/P_M)·T_M
        "q_motor_torque": [*q.sections(), motor_section(p)],
        # Q·G_R⁻¹·θ_H
        "q_ideal_theta": q.sections((ideal.inertia_kgm2, ideal.viscous_nms_per_rad, 0.0)),
        # Q·T_M
        "q_torque": q.sections(),
    }


BLOCK_INPUT: dict[str, int] = {
    "q_ph_theta": _THETA,
    "q_motor_theta": _THETA,
    "q_motor_torque": _TORQUE,
    "q_ideal_theta": _THETA,
    "q_torque": _TORQUE,
}
ESTIMATE_WEIGHTS: dict[str, float] = {"q_ph_theta": 1.0, "q_motor_theta": -1.0, "q_motor_torque": -1.0}


def law_weights(mode: AssistMode, gain: float) -> tuple[dict[str, float], float, float]:
    """T_M = Σ w_b·block_b + w_est·T̂_H + w_sensor·T_H_sensor for a mode: (w_b, w_est, w_sensor)."""
    if mode is AssistMode.OFF:
        return {}, 0.0, 0.0
    if mode is AssistMode.PROPORTIONAL:
        return {}, 0.0, gain
    if mode is AssistMode.PROPORTIONAL_ESTIMATED:
        return {}, gain, 0.0
    return {"q_torque": 1.0, "q_ideal_theta": -1.0}, 1.0, 0.0


class AssistController:
    """Discrete estimator and assist law; see the module docstring for the tick contract."""

    def __init__(self, config: AssistConfig) -> None:
        self._config = config
        specs = block_specs(config)
        self._blocks: dict[str, SectionCascade] = {
            name: SectionCascade(
                specs[name],
                config.dt_s,
                method=config.discretization,
                first_method="zoh" if BLOCK_INPUT[name] == _TORQUE else None,
            )
            for name in specs
        }
        self._theta_blocks = [(n, b) for n, b in self._blocks.items() if BLOCK_INPUT[n] == _THETA]
        self._torque_blocks = [(n, b) for n, b in self._blocks.items() if BLOCK_INPUT[n] == _TORQUE]
        # Per-tick plan (see _plan_law): bound methods and (slot, weight) pairs instead of dicts by name.
        if (len(self._theta_blocks), len(self._torque_blocks)) != (3, 2):  # compute() unpacks exactly these
            raise AssertionError(f"expected 3 angle-fed and 2 torque-fed blocks, got {list(self._blocks)}")
        self._theta_steps = tuple(b.step for _, b in self._theta_blocks)
        self._torque_outputs = tuple(b.output for _, b in self._torque_blocks)
        self._torque_updates = tuple(b.update for _, b in self._torque_blocks)
        self._all_sections = tuple(s for b in self._blocks.values() for s in b.sections)
        slot = {n: i for i, (n, _) in enumerate(self._theta_blocks + self._torque_blocks)}
        self._slot = slot
        self._estimate_terms = tuple((slot[n], w) for n, w in ESTIMATE_WEIGHTS.items())
        self._plan_law(config)
        self._pending = False

    @property
    def config(self) -> AssistConfig:
        return self._config

    @property
    def blocks(self) -> dict[str, SectionCascade]:
        return self._blocks

    def _plan_law(self, config: AssistConfig) -> None:
        """Precompute the law's terms for `config` (its mode and gain), so a tick looks up nothing by name."""
        weights, w_est, w_sensor = law_weights(config.mode, config.proportional_gain)
        self._law_terms = tuple((self._slot[n], w) for n, w in weights.items())
        self._w_est, self._w_sensor = w_est, w_sensor

    def compute(self, theta_h_rad: float, rider_torque_sensor_nm: float = 0.0) -> AssistOutput:
        """One tick: T̂_H and the law's T_M from θ_H(k) (rad) and the torque sensor (N·m).

        Advances the angle-fed blocks; `commit` must follow with the torque applied.
        """
        if self._pending:
            raise RuntimeError("compute() called twice without commit()")
        # block outputs by slot: the angle-fed blocks stepped, then the torque-fed ones (no
        # feedthrough: their input is irrelevant here)
        step_a, step_b, step_c = self._theta_steps  # block_specs has 3 angle-fed and 2 torque-fed blocks
        output_a, output_b = self._torque_outputs
        outputs = [step_a(theta_h_rad), step_b(theta_h_rad), step_c(theta_h_rad), output_a(0.0), output_b(0.0)]
        # Σ w·y accumulated from int 0, left to right: the terms and order of the sum() this replaced
        # (bit-identical to it on Python 3.11, whose sum() of floats adds sequentially)
        estimate = 0
        for i, w in self._estimate_terms:
            estimate = estimate + w * outputs[i]
        command = 0
        for i, w in self._law_terms:
            command = command + w * outputs[i]
        command = command + self._w_est * estimate + self._w_sensor * rider_torque_sensor_nm
        self._pending = True
        return AssistOutput(motor_torque_cmd_nm=command, rider_torque_est_nm=estimate)

    def commit(self, motor_torque_applied_nm: float) -> None:
        """Finish the tick with the torque the drive was actually given (after the limiter), N·m."""
        for update in self._torque_updates:
            update(motor_torque_applied_nm)
        self._pending = False

    def prepare(self, config: AssistConfig) -> "PreparedConfig":
        """Discretise the filters for `config` (≈10 ms of scipy): call off the control loop,
        then hand the result to `reconfigure` at a tick boundary, where it costs only floats."""
        if (config.sample_hz, config.discretization) != (self._config.sample_hz, self._config.discretization):
            raise ValueError("sample_hz and discretization cannot change while running")
        specs = block_specs(config)
        return PreparedConfig(config, {name: block.prepare(specs[name]) for name, block in self._blocks.items()})

    def reconfigure(self, config: "AssistConfig | PreparedConfig") -> None:
        """Apply a new configuration at a tick boundary, bumplessly.

        Mode and gain changes need nothing more; ω_c, Q variant and plant changes re-place every
        section's state (see `SectionCascade.retune`). The sample rate and discretisation are
        fixed for the controller's life. Pass a `PreparedConfig` from `prepare` to keep the
        tick cheap.
        """
        if self._pending:
            raise RuntimeError("reconfigure() between compute() and commit()")
        prepared = config if isinstance(config, PreparedConfig) else None
        new_config = prepared.config if prepared else config
        assert isinstance(new_config, AssistConfig)
        if (new_config.sample_hz, new_config.discretization) != (self._config.sample_hz, self._config.discretization):
            raise ValueError("sample_hz and discretization cannot change while running")
        if (new_config.plant, new_config.omega_c_hz, new_config.q_variant) != (
            self._config.plant,
            self._config.omega_c_hz,
            self._config.q_variant,
        ):
            if prepared is None:
                prepared = self.prepare(new_config)
            for name, block in self._blocks.items():
                block.retune(prepared.coefficients[name])
        self._config = new_config
        self._plan_law(new_config)

    def settle(self, theta_h_rad: float, motor_torque_nm: float = 0.0) -> None:
        """Put every block at rest for a handlebar held at θ_H (rad) under a constant T_M (N·m).

        Call at start and after `reset`: from zero states a handlebar that is not at 0 rad
        would look like a step of θ_H and kick T̂_H by about k·θ_H.
        """
        if self._pending:
            raise RuntimeError("settle() between compute() and commit()")
        for name, block in self._blocks.items():
            block.steady_state(theta_h_rad if BLOCK_INPUT[name] == _THETA else motor_torque_nm)

    def reset(self) -> None:
        """Zero every state (after a non-finite value, before a new run)."""
        for block in self._blocks.values():
            block.reset()
        self._pending = False

    def state_is_finite(self) -> bool:
        isfinite = math.isfinite
        for s in self._all_sections:  # a flat loop: this runs every tick
            if not (isfinite(s.x1) and isfinite(s.x2)):
                return False
        return True


def controller_state_space(
    config: AssistConfig, discrete: bool = True
) -> tuple[Matrix, Matrix, Matrix, Matrix]:
    """(A, B, C, D) of the controller as one LTI system, built from the same sections it runs.

    Inputs [θ_H, T_M applied, T_H sensor]; outputs [T_M law, T̂_H]. With `discrete` the
    matrices are those stepped in the loop (sample period config.dt_s); otherwise the
    continuous design they approximate.
    """
    controller = AssistController(config)
    per_block = {
        name: (block.discrete_ss() if discrete else block.continuous_ss()) for name, block in controller.blocks.items()
    }
    n_total = sum(A.shape[0] for A, _, _, _ in per_block.values())
    A = np.zeros((n_total, n_total))
    B = np.zeros((n_total, 3))
    C_blocks: dict[str, np.ndarray] = {}
    D_blocks: dict[str, np.ndarray] = {}
    offset = 0
    for name, (Ab, Bb, Cb, Db) in per_block.items():
        n = Ab.shape[0]
        A[offset : offset + n, offset : offset + n] = Ab
        B[offset : offset + n, BLOCK_INPUT[name]] = Bb[:, 0]
        row = np.zeros(n_total)
        row[offset : offset + n] = Cb[0]
        d = np.zeros(3)
        d[BLOCK_INPUT[name]] = Db[0, 0]
        C_blocks[name], D_blocks[name] = row, d
        offset += n
    est_C = sum(w * C_blocks[n] for n, w in ESTIMATE_WEIGHTS.items())
    est_D = sum(w * D_blocks[n] for n, w in ESTIMATE_WEIGHTS.items())
    weights, w_est, w_sensor = law_weights(config.mode, config.proportional_gain)
    law_C = w_est * est_C + sum((w * C_blocks[n] for n, w in weights.items()), np.zeros(n_total))
    law_D = w_est * est_D + sum((w * D_blocks[n] for n, w in weights.items()), np.zeros(3))
    law_D = law_D + np.array([0.0, 0.0, w_sensor])
    C = np.vstack([law_C, est_C])
    D = np.vstack([law_D, est_D])
    return A, B, C, D
