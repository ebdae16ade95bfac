"""The identification figures render from a real fit's diagnostics: Fig 7 and the FRF against the model."""

from __future__ import annotations

import io

import numpy as np
from matplotlib.image import imread

from controller.identification import Recording, fit_handlebar, fit_spring, motor_to_handlebar_response
from controller.parameter_sets import Estimate
from controller.identification_protocols import HandlebarProtocol, SpringProtocol
from controller.parameter_sets import BUILTIN, TABLE_I
from controller.params import TABLE_I_IDEAL
from hwio.sim import SimBike
from server.identification_plots import frequency_response_png, twist_plot_png


def _record(bike: SimBike, protocol: object) -> Recording:
    bike.configure(**protocol.sim_knobs)  # type: ignore[attr-defined]
    n = int(protocol.duration_s * 1000)  # type: ignore[attr-defined]
    rows = np.empty((n, 3))
    for i in range(n):
        s = bike.read()
        torque = protocol.torque(i * 0.001)  # type: ignore[attr-defined]
        bike.write(torque)
        rows[i] = (s.theta_h_rad, s.theta_m_rad, torque)
    return Recording(rows[:, 0], rows[:, 1], rows[:, 2], 1000.0)


def _image(png: bytes) -> np.ndarray:
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    return imread(io.BytesIO(png))


def test_fig7_and_the_frequency_response_render() -> None:
    bike = SimBike(mass_kg=6.0, spring="A")
    spring = fit_spring(_record(bike, SpringProtocol(cycles=1)))
    k = spring.parameters["k_nm_per_rad"]
    twist = _image(twist_plot_png(spring.diagnostics, k.as_dict()))
    assert twist.shape[0] > 500 and twist.shape[1] > 700 and twist.std() > 0.05  # a drawn figure, not a blank

    chirp = HandlebarProtocol(sweep_s=20.0)
    recording = _record(bike, chirp)
    bar = fit_handlebar(recording, Estimate(k.value, k.ci95), chirp.f1_hz)
    running = motor_to_handlebar_response(recording, BUILTIN[TABLE_I].plant(TABLE_I_IDEAL))
    running["label"] = "Table I"
    frf = _image(frequency_response_png([bar.diagnostics["frequency_response"], running]))
    assert frf.shape[0] > 700 and frf.std() > 0.05
