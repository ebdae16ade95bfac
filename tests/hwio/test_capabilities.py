"""What a backend is, declared by its class (hwio.base.BackendCapabilities) and read through the
registry without opening it; the default is the safe one (real hardware, nothing optional)."""

from __future__ import annotations

from typing import Any

import pytest

from controller.sample import SensorSample
from hwio.base import BackendCapabilities, BikeIO
from hwio.can_backend import CanBike
from hwio.registry import backend_capabilities, backend_class
from hwio.sim import SimBike


class _Minimal(BikeIO):
    """A plug-in that declares nothing."""

    def read(self) -> SensorSample:
        return SensorSample(t_s=0.0, theta_h_rad=0.0, theta_m_rad=0.0, rider_torque_nm=0.0)

    def write(self, motor_torque_nm: float) -> None:
        pass

    def close(self) -> None:
        pass


def test_the_simulated_bike_declares_itself_simulated_with_sim_knobs() -> None:
    caps = backend_capabilities("sim")
    assert caps is SimBike.capabilities
    assert caps == BackendCapabilities(real_hardware=False, sim_knobs=True, frame_tap=False, paced_by_sensor_cycle=False)


def test_the_can_bike_declares_real_hardware_with_a_frame_tap_paced_by_its_sensor_cycle() -> None:
    caps = backend_capabilities("can")
    assert caps is CanBike.capabilities
    assert caps == BackendCapabilities(real_hardware=True, sim_knobs=False, frame_tap=True, paced_by_sensor_cycle=True)


def test_a_backend_that_declares_nothing_is_real_hardware_with_nothing_optional() -> None:
    caps = _Minimal.capabilities
    assert caps.real_hardware and not (caps.sim_knobs or caps.frame_tap or caps.paced_by_sensor_cycle)
    bike = _Minimal()
    assert bike.sim_config is None and bike.cycles_last_read == 1
    with pytest.raises(NotImplementedError):
        bike.configure(mass_kg=1.0)


def test_module_class_names_are_read_from_the_class_without_opening_it() -> None:
    # a CanBike on an interface that does not exist: its class is read, no bus is opened
    assert backend_class("hwio.can_backend:CanBike") is CanBike
    assert backend_capabilities("hwio.can_backend:CanBike").real_hardware
    assert backend_capabilities("tests.server.fake_backends:HardwareBike") == BackendCapabilities()
    assert not backend_capabilities("tests.server.fake_backends:FakeBike").real_hardware


@pytest.mark.parametrize("name", ["no_such_module:Bike", "hwio.sim:NoSuchClass", "hwio.sim:SimConfig", "unregistered"])
def test_a_backend_that_cannot_be_resolved_is_treated_as_real_hardware(name: str) -> None:
    assert backend_capabilities(name) == BackendCapabilities()  # the policy's safe default
    with pytest.raises(ValueError):
        backend_class(name)  # opening it says what is wrong


def test_sim_knobs_make_a_backend_simulated() -> None:
    with pytest.raises(ValueError, match="sim_knobs"):
        BackendCapabilities(sim_knobs=True)  # real_hardware defaults to True


def test_a_declaration_the_class_does_not_back_is_refused_when_it_is_defined() -> None:
    with pytest.raises(TypeError, match="configure"):
        type("NoConfigure", (_Minimal,), {"capabilities": BackendCapabilities(real_hardware=False, sim_knobs=True)})
    with pytest.raises(TypeError, match="frame_tap"):
        type("NoTap", (_Minimal,), {"capabilities": BackendCapabilities(frame_tap=True)})
    with pytest.raises(TypeError, match="BackendCapabilities"):
        type("NotADeclaration", (_Minimal,), {"capabilities": {"real_hardware": False}})

    def paced_by_simulation(self: Any) -> bool:
        return True

    with pytest.raises(TypeError, match="capabilities"):  # the old probed property: declare it instead
        type("OldStyle", (_Minimal,), {"paced_by_simulation": property(paced_by_simulation)})
