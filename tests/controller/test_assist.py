"""Estimator and assist laws: recovery of a known rider torque, the four laws, bumpless
retuning and mode switching, both springs."""

import math

import numpy as np
import pytest

from controller.assist import AssistConfig, AssistController, AssistMode
from controller.linear_sim import simulate, sine_torque
from controller.models import plant_state_space, zoh
from controller.params import SpringType, default_params
from controller.qfilter import QFilter

SPRINGS = [SpringType.A, SpringType.B]


@pytest.mark.parametrize("spring", SPRINGS)
@pytest.mark.parametrize("fc", [5.0, 8.0, 15.0])
def test_estimator_recovers_a_known_rider_torque_after_settling(spring: SpringType, fc: float) -> None:
    """With the model exact, T̂_H = Q·T_H: the error after settling is |1 − Q(jω)|·A."""
    amplitude, freq = 0.5, 0.3
    config = AssistConfig(plant=default_params(spring), omega_c_hz=fc, mode=AssistMode.OFF)
    run = simulate(config, duration_s=12.0, rider_torque=sine_torque(amplitude, freq, ramp_s=0.0))
    settled = run.t_s > 6.0
    err = np.max(np.abs(run.rider_torque_est_nm[settled] - run.rider_torque_nm[settled]))
    q = QFilter(fc).response(np.array([2j * math.pi * freq]))[0]
    bound = abs(1.0 - q) * amplitude
    assert err < 1.2 * bound + 2e-3 * amplitude
    assert err > 0.5 * bound  # it really is Q's lag, not a lucky zero


@pytest.mark.parametrize("spring", SPRINGS)
def test_estimator_behaves_the_same_for_both_springs(spring: SpringType) -> None:
    config = AssistConfig(plant=default_params(spring), omega_c_hz=8.0, mode=AssistMode.OFF)
    run = simulate(config, duration_s=10.0, rider_torque=sine_torque(0.5, 0.3, ramp_s=0.0))
    reference = simulate(
        AssistConfig(plant=default_params("B"), omega_c_hz=8.0, mode=AssistMode.OFF),
        duration_s=10.0,
        rider_torque=sine_torque(0.5, 0.3, ramp_s=0.0),
    )
    settled = run.t_s > 5.0
    np.testing.assert_allclose(run.rider_torque_est_nm[settled], reference.rider_torque_est_nm[settled], atol=5e-3)


def test_off_law_commands_nothing_and_proportional_laws_scale() -> None:
    base = AssistConfig(omega_c_hz=8.0, proportional_gain=1.5)
    controllers = {mode: AssistController(AssistConfig(**{**base.__dict__, "mode": mode})) for mode in AssistMode}
    rng = np.random.default_rng(3)
    for k in range(300):
        theta = 0.3 * math.sin(k * 0.01)
        sensor = float(rng.normal())
        out = {mode: c.compute(theta, sensor) for mode, c in controllers.items()}
        assert out[AssistMode.OFF].motor_torque_cmd_nm == 0.0
        assert out[AssistMode.PROPORTIONAL].motor_torque_cmd_nm == pytest.approx(1.5 * sensor)
        pe = out[AssistMode.PROPORTIONAL_ESTIMATED]
        assert pe.motor_torque_cmd_nm == pytest.approx(1.5 * pe.rider_torque_est_nm)
        for c in controllers.values():
            c.commit(0.0)
    # Fed the same inputs and applied torque, every mode computes the same estimate.
    estimates = {c.compute(0.1, 0.0).rider_torque_est_nm for c in controllers.values()}
    assert max(estimates) - min(estimates) < 1e-12


def _closed_loop_with_switch(before: AssistConfig, after: AssistConfig, switch_k: int, n: int, naive: bool = False):
    """Linear loop (exact ZOH plant) switching configuration at tick `switch_k`; returns T_M."""

    def discrete_plant(config: AssistConfig):
        Ap, Bp, Cp, _ = plant_state_space(config.plant)
        return (*zoh(Ap, Bp, config.dt_s), Cp)

    Ad, Bd, Cp = discrete_plant(before)
    controller = AssistController(before)
    x = np.zeros(4)
    torque = sine_torque(0.02, 0.2, ramp_s=2.0)(np.arange(n) * before.dt_s)
    out = np.empty(n)
    thetas = np.empty(n)
    for k in range(n):
        if k == switch_k:
            # A spring change in the controller follows the mechanic's swap of the real spring.
            Ad, Bd, Cp = discrete_plant(after)
            if naive:
                controller = AssistController(after)
            else:
                controller.reconfigure(after)
        theta = float(Cp[0] @ x)
        cmd = controller.compute(theta, float(torque[k])).motor_torque_cmd_nm
        controller.commit(cmd)
        out[k], thetas[k] = cmd, theta
        x = Ad @ x + Bd @ np.array([cmd, torque[k]])
    return out, thetas, torque


@pytest.mark.parametrize(
    "change",
    [
        {"omega_c_hz": 12.0},
        {"omega_c_hz": 4.0},
        {"omega_c_hz": 8.0, "q_variant": "paper_printed"},
    ],
    ids=["wc_up", "wc_down", "q_variant"],
)
def test_retuning_is_bumpless(change: dict) -> None:
    before = AssistConfig(omega_c_hz=8.0).with_paper_target()
    after = AssistConfig(**{**before.__dict__, **change})
    switch_k, n = 6000, 6400
    smooth, thetas, torque = _closed_loop_with_switch(before, after, switch_k, n)
    naive, _, _ = _closed_loop_with_switch(before, after, switch_k, n, naive=True)
    # What the new law itself demands: the output of a controller that had the new tuning all
    # along, fed the same θ_H and applied-torque history.
    reference = AssistController(after)
    ref_out = np.empty(n)
    for k in range(n):
        ref_out[k] = reference.compute(float(thetas[k]), float(torque[k])).motor_torque_cmd_nm
        reference.commit(float(smooth[k]))
    scale = np.max(np.abs(smooth[:switch_k]))
    excess = abs(smooth[switch_k] - ref_out[switch_k])  # step beyond what the new law demands
    naive_deviation = np.max(np.abs(naive[switch_k:] - ref_out[switch_k:]))
    # Residual: the quasi-static placement ignores the input's third derivative and the free
    # ringing of the motor model (measured ≤ 7 % of the T_M range, 18 mN·m, for 8 → 4 Hz).
    assert excess < 0.08 * scale
    assert naive_deviation > 20.0 * excess  # starting the new filters from zero kicks the motor
    # And no transient grows out of the switch: the gap stays as small and dies out in 0.4 s.
    gap = np.abs(smooth[switch_k:] - ref_out[switch_k:])
    assert np.max(gap) < 0.08 * scale
    assert gap[-1] < 0.01 * scale


@pytest.mark.parametrize("spring", ["A", "B"])
def test_spring_swap_at_rest_commands_nothing(spring: str) -> None:
    """Springs are swapped with the bike at rest: the first tick after the change must not move
    the motor (the new law demands nothing of a handlebar at rest)."""
    other = "A" if spring == "B" else "B"
    controller = AssistController(AssistConfig(plant=default_params(other)))
    controller.settle(0.2)
    for _ in range(3000):
        controller.compute(0.2, 0.0)
        controller.commit(0.0)
    controller.reconfigure(AssistConfig(plant=default_params(spring)))
    for _ in range(200):
        out = controller.compute(0.2, 0.0)
        assert abs(out.motor_torque_cmd_nm) < 1e-9
        controller.commit(out.motor_torque_cmd_nm)


def test_mode_switch_finds_consistent_states() -> None:
    """Off → DOB: the first DOB output equals that of a controller that ran DOB's filters all
    along on the same inputs, i.e. only what the new law itself demands."""
    off = AssistController(AssistConfig(mode=AssistMode.OFF))
    shadow = AssistController(AssistConfig(mode=AssistMode.DOB))
    for k in range(2000):
        theta = 0.4 * math.sin(2 * math.pi * 0.3 * k * 1e-3)
        off.compute(theta, 0.0)
        shadow.compute(theta, 0.0)
        off.commit(0.0)
        shadow.commit(0.0)  # both drives got zero torque
    off.reconfigure(AssistConfig(mode=AssistMode.DOB))
    a, b = off.compute(0.41, 0.0), shadow.compute(0.41, 0.0)
    assert a.motor_torque_cmd_nm == pytest.approx(b.motor_torque_cmd_nm, rel=1e-12, abs=1e-15)


def test_settle_starts_without_a_kick() -> None:
    """A handlebar resting at 0.3 rad at start-up: settled, nothing is estimated or commanded;
    from zero states the same start would look like a step and kick the motor."""
    settled, cold = AssistController(AssistConfig()), AssistController(AssistConfig())
    settled.settle(0.3)
    a, b = settled.compute(0.3), cold.compute(0.3)
    assert abs(a.motor_torque_cmd_nm) < 1e-9 and abs(a.rider_torque_est_nm) < 1e-9
    assert abs(b.rider_torque_est_nm) > 1e-3


def test_contract_violations_are_refused() -> None:
    c = AssistController(AssistConfig())
    c.compute(0.0)
    with pytest.raises(RuntimeError):
        c.compute(0.0)
    with pytest.raises(RuntimeError):
        c.reconfigure(AssistConfig(omega_c_hz=5.0))
    c.commit(0.0)
    with pytest.raises(ValueError):
        c.reconfigure(AssistConfig(sample_hz=500.0))


@pytest.mark.parametrize(
    "kwargs",
    [{"omega_c_hz": 0.1}, {"omega_c_hz": math.nan}, {"sample_hz": 50.0}, {"proportional_gain": -1.0},
     {"mode": "turbo"}, {"omega_c_hz": 150.0, "sample_hz": 300.0}, {"discretization": "euler"}],
)
def test_bad_configuration_is_rejected(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        AssistConfig(**kwargs)


@pytest.mark.parametrize("new_fc", [8.001, 8.5])
def test_small_retune_moves_nothing_even_with_transients_in_the_filters(new_fc: float) -> None:
    """Rough input (white rider torque, so every filter carries transients): a small change of
    ω_c may only move the outputs by about what the change itself implies; re-placing whole
    states at their quasi-static values would discard those transients and jump."""
    config = AssistConfig(omega_c_hz=8.0, mode=AssistMode.OFF)
    controller = AssistController(config)
    rng = np.random.default_rng(5)

    Ap, Bp, Cp, _ = plant_state_space(config.plant)
    Ad, Bd = zoh(Ap, Bp, config.dt_s)
    x = np.zeros(4)
    estimates = []
    switch_k = 3000
    for k in range(switch_k + 50):
        if k == switch_k:
            controller.reconfigure(AssistConfig(omega_c_hz=new_fc, mode=AssistMode.OFF))
        torque = 0.5 * rng.standard_normal()
        theta = float(Cp[0] @ x)
        estimates.append(controller.compute(theta, torque).rider_torque_est_nm)
        controller.commit(0.0)
        x = Ad @ x + Bd @ np.array([0.0, torque])
    steps = np.abs(np.diff(estimates))
    normal = np.max(steps[switch_k - 500 : switch_k - 1])
    assert steps[switch_k - 1] < 1.5 * normal


@pytest.mark.parametrize("mode", [AssistMode.DOB, AssistMode.BICYCLE])
def test_a_controller_built_from_a_prepared_config_discretises_nothing_and_equals_one_that_did(
        mode: AssistMode, monkeypatch: pytest.MonkeyPatch) -> None:
    """The loop process builds its controller from `prepare`'s result: the same arrays, bit for bit,
    as a controller that discretised the configuration itself, and no call into scipy (the
    discretisation and the bicycle law's table are made to fail here)."""
    import controller.assist as assist
    import controller.sections as sections

    config = AssistConfig(omega_c_hz=3.0, mode=mode)
    direct = AssistController(config)
    prepared = AssistController(AssistConfig()).prepare(config)

    def refused(*_: object) -> None:
        raise AssertionError("scipy called while building from a prepared config")

    monkeypatch.setattr(sections, "discretize_section", refused)
    monkeypatch.setattr(assist, "_bicycle_tables", refused)
    built = AssistController(prepared)
    for name in ("coef", "state", "bounds", "plan"):
        np.testing.assert_array_equal(getattr(built.arrays, name), getattr(direct.arrays, name))
    assert (built.bicycle_arrays is None) == (mode is not AssistMode.BICYCLE)
    if built.bicycle_arrays is not None and direct.bicycle_arrays is not None:
        np.testing.assert_array_equal(built.bicycle_arrays.parameters, direct.bicycle_arrays.parameters)
        np.testing.assert_array_equal(built.bicycle_arrays.table, direct.bicycle_arrays.table)
    for theta in (0.0, 0.01, 0.02):
        a, b = built.compute(theta), direct.compute(theta)
        assert a == b
        built.commit(a.motor_torque_cmd_nm)
        direct.commit(b.motor_torque_cmd_nm)
