"""The moving bicycle: the linearised Whipple–Carvallo model, the front-seat load, the steering drive.

**Bicycle.** Meijaard, Papadopoulos, Ruina & Schwab (2007), *Linearized dynamics equations for
the balance and steer of a bicycle: a benchmark and review*, Proc. R. Soc. A 463:1955–1982:

    M·q̈ + v·C1·q̇ + (g·K0 + v²·K2)·q = f,    q = [φ, δ],  f = [T_φ, T_δ]

with the canonical 2×2 matrices computed from the benchmark parameterisation (Table 1: wheelbase w,
trail c, steer-axis tilt λ, the rear wheel R, rear frame B with the rider, front frame H, front
wheel F) by `bicycleparameters.bicycle.benchmark_par_to_canonical` (J. K. Moore's library, PyPI
`bicycleparameters`, imported lazily: its package import pulls matplotlib). Meijaard's axes are x
forward, z down, so φ is roll to the right and δ steer to the right. This project counts roll left
and steer (handlebar) counter-clockwise seen from above as positive, i.e. (φ, δ)_project = −(φ, δ)
and torques likewise; a linear equation is unchanged when every q and f changes sign, so the
matrices apply as they are.

**Front-seat load.** The toddler on the front seat turns with the handlebar, so it is lumped into
the front frame H: masses add, the centre of mass is the mass-weighted mean, and the inertia tensor
about the new centre of mass is the sum of each body's central tensor moved there by the
parallel-axis theorem, I = I_c + m·(|d|²·E − d·dᵀ) (`lump_into_front_frame`). Its position is a
parameter (`LoadGeometry`).

**Steering drive joined to the steer DOF** (`coupled_state_space`). The handlebar side of the
paper's spring is the front frame, so θ_H = δ. The motor stator sits on the rear frame and its rotor
angle θ_M is measured from the rear frame (every Table I value referred to the handlebar axis,
MODEL_NOTES 5); the spring acts between rotor and front frame, the motor torque between stator
(rear frame) and rotor. As generalised forces (virtual work of each action–reaction pair):

    M·q̈ + v·C1·q̇ + (g·K0 + v²·K2)·q = [T_φ,  T_H + k·(θ_M − δ) − C_s·δ̇]
    J_M·θ̈_M = T_M − k·(θ_M − δ) − C_M·θ̇_M

T_H (rider) acts between the rider's hands and the rider's body, i.e. between front and rear
frame: a pure steer torque. The rotor's coupling to the rear frame's own rotation (J_M/N times the
frame's rate about the steer axis, N the unknown gear ratio) and its gyroscopic terms are neglected.

*No double counting:* the paper's J_H (and J_R) is the rig's handlebar inertia about the steering
axis; on the moving bicycle the whole front frame's inertia — fork, handlebar, front wheel, seat and
toddler — is inside M (its steer row), so J_H is **not** added to it. Only what the Whipple model
lacks is added: the steering bearing's viscous term C_s (= C_H of `handlebar_for_mass`, which grows
with the load the bearing carries) and, in the simulation, its Coulomb term. J_H, C_H stay what the
*controller* assumes (its nominal model in `AssistConfig.plant`).

**Assist closed loop** (`assisted_closed_loop`): the plant above with the controller of
`controller.assist.controller_state_space` (inputs θ_H, T_M applied, T_H sensor), the law's T_M
applied unlimited; continuous, or discrete as run (plant ZOH at the controller's rate).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from functools import cached_property
from typing import Any
from collections.abc import Callable, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq

from controller.assist import AssistConfig, controller_state_space
from controller.models import zoh
from controller.params import (
    SPRING_STIFFNESS_NM_PER_RAD,
    TABLE_I_IDEAL,
    TABLE_I_LOAD_MASS_KG,
    TABLE_I_LOADED,
    TABLE_I_MOTOR,
    AxisParams,
    SpringType,
    handlebar_for_mass,
)
from controller.sections import Matrix

GRAVITY_M_S2 = 9.81
"""g of the benchmark (Meijaard et al. 2007, Table 1), m/s²."""
RIGID_MODE_TOL = 1e-6
"""|s| (rad/s) below which an eigenvalue at two unrelated speeds counts as a rigid-body (neutral) mode."""
OSCILLATORY_TOL = 1e-9
"""|Im s| (rad/s) above which an eigenvalue counts as oscillatory (weave-like)."""
SPEED_SEARCH_MAX_M_S = 15.0
SPEED_SEARCH_STEP_M_S = 0.05


# --- parameters ------------------------------------------------------------------------------


@dataclass(frozen=True)
class WhippleParameters:
    """The benchmark parameterisation (Meijaard et al. 2007, Table 1), SI units, axes x fwd / z down.

    Attributes:
        w: wheelbase, m.  c: trail, m.  lam: steer-axis tilt from vertical, rad.
        rR, mR, IRxx, IRyy: rear wheel radius (m), mass (kg), inertias (kg·m²).
        xB, zB, mB, IBxx, IByy, IBzz, IBxz: rear frame with rider: centre of mass (m), mass, inertias.
        xH, zH, mH, IHxx, IHyy, IHzz, IHxz: front frame (fork, handlebar, and whatever is lumped in).
        rF, mF, IFxx, IFyy: front wheel.
    """

    w: float
    c: float
    lam: float
    rR: float
    mR: float
    IRxx: float
    IRyy: float
    xB: float
    zB: float
    mB: float
    IBxx: float
    IByy: float
    IBzz: float
    IBxz: float
    xH: float
    zH: float
    mH: float
    IHxx: float
    IHyy: float
    IHzz: float
    IHxz: float
    rF: float
    mF: float
    IFxx: float
    IFyy: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f"bicycle parameter {f.name} must be a finite number, got {value!r}")
        for name in ("w", "rR", "rF", "mR", "mB", "mH", "mF"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"bicycle parameter {name} must be positive, got {getattr(self, name)!r}")
        if not -math.pi / 2 < self.lam < math.pi / 2:
            raise ValueError(f"steer-axis tilt lam must be within ±π/2 rad, got {self.lam!r}")
        for body in ("B", "H"):
            inertia_tensor(getattr(self, f"I{body}xx"), getattr(self, f"I{body}yy"), getattr(self, f"I{body}zz"),
                           getattr(self, f"I{body}xz"), name=f"body {body}")
        for wheel in ("R", "F"):
            ixx, iyy = getattr(self, f"I{wheel}xx"), getattr(self, f"I{wheel}yy")
            # an axisymmetric wheel: Izz = Ixx, and the triangle inequality Iyy ≤ Ixx + Izz
            inertia_tensor(ixx, iyy, ixx, 0.0, name=f"wheel {wheel}")

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    @staticmethod
    def from_mapping(values: Mapping[str, Any]) -> WhippleParameters:
        """A custom set from a JSON-able mapping with exactly the 25 benchmark names; ValueError otherwise."""
        names = {f.name for f in fields(WhippleParameters)}
        unknown, missing = set(values) - names, names - set(values)
        if unknown or missing:
            raise ValueError(f"bicycle parameters: unknown {sorted(unknown)}, missing {sorted(missing)}")
        return WhippleParameters(**{name: float(values[name]) for name in names})


def inertia_tensor(ixx: float, iyy: float, izz: float, ixz: float, name: str = "body") -> NDArray[np.float64]:
    """The 3×3 central inertia tensor of a laterally symmetric body (Ixy = Iyz = 0), kg·m².

    Raises ValueError unless it is a physical tensor: positive definite and its principal
    moments satisfy the triangle inequality (no moment exceeds the sum of the other two).
    """
    tensor = np.array([[ixx, 0.0, ixz], [0.0, iyy, 0.0], [ixz, 0.0, izz]])
    principal = np.linalg.eigvalsh(tensor)
    if principal[0] <= 0.0 or principal[2] > principal[0] + principal[1] + 1e-12:
        raise ValueError(f"{name}: inertia (Ixx, Iyy, Izz, Ixz) = ({ixx}, {iyy}, {izz}, {ixz}) kg·m² is not physical")
    return tensor


BENCHMARK = WhippleParameters(
    w=1.02, c=0.08, lam=math.pi / 10,
    rR=0.3, mR=2.0, IRxx=0.0603, IRyy=0.12,
    xB=0.3, zB=-0.9, mB=85.0, IBxx=9.2, IByy=11.0, IBzz=2.8, IBxz=2.4,
    xH=0.9, zH=-0.7, mH=4.0, IHxx=0.05892, IHyy=0.06, IHzz=0.00708, IHxz=-0.00756,
    rF=0.35, mF=3.0, IFxx=0.1405, IFyy=0.28,
)  # fmt: skip
"""Meijaard et al. (2007), Table 1, exactly (their values are exact, no round-off)."""


@dataclass(frozen=True)
class RigidBody:
    """A laterally symmetric rigid body in the bicycle's reference configuration.

    Attributes:
        mass_kg: mass, kg.
        x_m, z_m: centre of mass, m (x forward from the rear contact point, z down: z < 0 is above ground).
        ixx, iyy, izz, ixz: central inertia tensor components, kg·m² (the benchmark's convention).
    """

    mass_kg: float
    x_m: float
    z_m: float
    ixx: float
    iyy: float
    izz: float
    ixz: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            if not math.isfinite(getattr(self, f.name)):
                raise ValueError(f"{f.name} must be finite, got {getattr(self, f.name)!r}")
        if self.mass_kg < 0.0:
            raise ValueError(f"mass_kg must be ≥ 0, got {self.mass_kg!r}")
        if self.mass_kg > 0.0:
            inertia_tensor(self.ixx, self.iyy, self.izz, self.ixz, name="lumped body")

    @staticmethod
    def box(mass_kg: float, x_m: float, z_m: float, length_m: float, width_m: float, height_m: float) -> RigidBody:
        """A uniform box (fore–aft length, lateral width, height), its edges along the axes."""
        m = mass_kg
        return RigidBody(
            m, x_m, z_m,
            ixx=m * (width_m**2 + height_m**2) / 12.0,
            iyy=m * (length_m**2 + height_m**2) / 12.0,
            izz=m * (length_m**2 + width_m**2) / 12.0,
        )  # fmt: skip

    def steer_axis_inertia(self, bike: WhippleParameters) -> float:
        """The body's moment of inertia about the steering axis of `bike`, kg·m² (parallel-axis theorem)."""
        axis = np.array([math.sin(bike.lam), 0.0, math.cos(bike.lam)])  # unit vector along the axis (down)
        ground_point = np.array([bike.w + bike.c, 0.0, 0.0])  # where the axis meets the ground
        offset = np.array([self.x_m, 0.0, self.z_m]) - ground_point
        perpendicular = offset - axis * float(axis @ offset)
        tensor = np.array([[self.ixx, 0.0, self.ixz], [0.0, self.iyy, 0.0], [self.ixz, 0.0, self.izz]])
        return float(axis @ tensor @ axis) + self.mass_kg * float(perpendicular @ perpendicular)


def lump_into_front_frame(bike: WhippleParameters, body: RigidBody) -> WhippleParameters:
    """`bike` with `body` rigidly attached to its front frame H (see the module docstring).

    Invariants: mass and first moment are conserved; the result's tensor is the sum of both bodies'
    tensors about the combined centre of mass. A zero-mass body returns `bike` unchanged.
    """
    if body.mass_kg == 0.0:
        return bike
    m_h, m_l = bike.mH, body.mass_kg
    m = m_h + m_l
    x = (m_h * bike.xH + m_l * body.x_m) / m
    z = (m_h * bike.zH + m_l * body.z_m) / m

    def moved(mass: float, bx: float, bz: float, ixx: float, iyy: float, izz: float, ixz: float) -> tuple[float, ...]:
        dx, dz = bx - x, bz - z  # parallel axis: I + m(|d|²E − d dᵀ), d = (dx, 0, dz)
        return ixx + mass * dz * dz, iyy + mass * (dx * dx + dz * dz), izz + mass * dx * dx, ixz - mass * dx * dz

    h = moved(m_h, bike.xH, bike.zH, bike.IHxx, bike.IHyy, bike.IHzz, bike.IHxz)
    b = moved(m_l, body.x_m, body.z_m, body.ixx, body.iyy, body.izz, body.ixz)
    return replace(bike, mH=m, xH=x, zH=z, IHxx=h[0] + b[0], IHyy=h[1] + b[1], IHzz=h[2] + b[2], IHxz=h[3] + b[3])


# --- the toddler e-bike ------------------------------------------------------------------------

_LAM_TODDLER = math.radians(20.0)
TODDLER_EBIKE_BASE = WhippleParameters(
    w=1.10, c=0.06, lam=_LAM_TODDLER,
    rR=0.26, mR=4.0, IRxx=0.6 * 4.0 * 0.26**2 / 2, IRyy=0.6 * 4.0 * 0.26**2,
    xB=0.355, zB=-0.83, mB=82.0, IBxx=9.2 * 82 / 85, IByy=11.0 * 82 / 85, IBzz=2.8 * 82 / 85, IBxz=2.4 * 82 / 85,
    xH=0.87, zH=-0.75, mH=3.5, IHxx=0.05892 * 3.5 / 4, IHyy=0.06 * 3.5 / 4, IHzz=0.00708 * 3.5 / 4,
    IHxz=-0.00756 * 3.5 / 4,
    rF=0.26, mF=2.5, IFxx=0.6 * 2.5 * 0.26**2 / 2, IFyy=0.6 * 2.5 * 0.26**2,
)  # fmt: skip
"""The child-carrier e-bike without its front seat. Every value is an estimate (no bike was measured):

- w 1.10 m, c 0.06 m, λ 20°: wheelbase, trail and steer-axis tilt typical of Japanese 20-inch
  child-carrier e-bikes (upright step-through frame, slack head angle ≈ 70°).
- rR = rF = 0.26 m: a 20 × 2.125 tyre on the 406 mm rim (203 mm + ≈ 57 mm tyre height).
- wheels mR 4.0 kg (internal-gear hub, roller brake, heavy-duty tyre), mF 2.5 kg; spin inertia
  0.6·m·r² (between a hoop, 1.0, and the benchmark's 0.67 — more of the mass sits in the hub),
  diametral = half of it (thin axisymmetric wheel, as in the benchmark).
- rear frame B = rider 60 kg (an adult of the parents' group) with centre of mass 0.97 m high and
  0.32 m ahead of the rear axle (upright posture), plus frame, battery, mid-drive motor, rack and
  stand 22 kg at (0.45, −0.45) m: together 82 kg at (0.355, −0.83) m. Its central inertia is the
  benchmark's B (which also holds a rider) scaled by mass, 82/85.
- front frame H without the seat (fork, swept-back handlebar, stem, seat bracket, lamp): 3.5 kg at
  (0.87, −0.75) m, the benchmark's H inertia scaled by mass, 3.5/4.
"""

FRONT_SEAT_SHELL = RigidBody.box(2.5, 1.09, -0.85, 0.35, 0.32, 0.30)
"""The empty front child seat (shell, harness, mount), 2.5 kg: an estimate for the class of seats on
the handlebar ahead of the steering axis, over the front wheel, modelled as a uniform box."""

FRONT_SEAT_MAX_LOAD_KG = 15.0
"""The class limit of front child seats in Japan (children aged 1 to under 4, up to 15 kg and 1 m
tall: JIS D 9453's front-seat class). Loads above it are accepted, as extrapolation."""

TODDLER_COM_HEIGHT_M = 0.95
"""Height of a seated toddler's centre of mass above ground, m: seat base ≈ 0.80 m over the 20-inch
front wheel, plus ≈ 0.15 m to the centre of mass of a seated child (estimate)."""


def toddler_body(mass_kg: float, ahead_of_axis_m: float | None = None, height_m: float = TODDLER_COM_HEIGHT_M,
                 bike: WhippleParameters = TODDLER_EBIKE_BASE) -> RigidBody:
    """The toddler as a uniform box 0.25 × 0.25 × 0.45 m (fore–aft × lateral × height: a seated child
    of 1–4 years), its centre of mass `height_m` above ground and `ahead_of_axis_m` ahead of the
    steering axis (perpendicular distance).

    Default distance: the one at which the paper's 10 kg test mass adds exactly J_H − J_R of Table I
    (0.7614 kg·m²) about the steering axis, box inertia included (≈ 0.26 m; `LOAD_RADIUS_M` is the
    same equivalence for a point mass, 0.276 m), so the moving bike and the rig agree on what the
    load does to the steer inertia.
    """
    length, width, height = 0.25, 0.25, 0.45
    if ahead_of_axis_m is None:
        reference = RigidBody.box(TABLE_I_LOAD_MASS_KG, 0.0, 0.0, length, width, height)
        axis = np.array([math.sin(bike.lam), 0.0, math.cos(bike.lam)])
        tensor = np.diag([reference.ixx, reference.iyy, reference.izz])
        central = float(axis @ tensor @ axis)
        target = TABLE_I_LOADED.inertia_kgm2 - TABLE_I_IDEAL.inertia_kgm2
        ahead_of_axis_m = math.sqrt((target - central) / TABLE_I_LOAD_MASS_KG)
    z = -height_m
    # The axis passes the ground at x = w + c and leans back by lam; at height h it is at
    # x = w + c − h·tan(lam). A point ahead of it by a perpendicular distance d is d/cos(lam) further.
    x = bike.w + bike.c - height_m * math.tan(bike.lam) + ahead_of_axis_m / math.cos(bike.lam)
    return RigidBody.box(mass_kg, x, z, length, width, height)


@dataclass(frozen=True)
class BicycleParameterSet:
    """A named bicycle and what it carries (not to be confused with `controller.parameter_sets.ParameterSet`,
    the steering plant's k, J_H, … of the standstill rig).

    Attributes:
        name: "benchmark", "toddler_ebike" or "custom".
        bicycle: the bicycle without the front-seat load (seat shell included where there is one).
        has_front_seat: whether a load may be placed (the benchmark has no seat).
        has_steer_drive: whether the bike has the paper's spring and motor (the benchmark has not).
        description: what the set is and where its numbers come from, for a reader of the analysis.
    """

    name: str
    bicycle: WhippleParameters
    has_front_seat: bool
    has_steer_drive: bool
    description: str = ""


TODDLER_EBIKE = lump_into_front_frame(TODDLER_EBIKE_BASE, FRONT_SEAT_SHELL)

PARAMETER_SETS: dict[str, BicycleParameterSet] = {
    "benchmark": BicycleParameterSet(
        "benchmark", BENCHMARK, has_front_seat=False, has_steer_drive=False,
        description="The benchmark bicycle of Meijaard, Papadopoulos, Ruina & Schwab (2007), Table 1, exactly: "
        "the 2-DOF Whipple–Carvallo model (roll, steer), no front seat, no steering drive."),
    "toddler_ebike": BicycleParameterSet(
        "toddler_ebike", TODDLER_EBIKE, has_front_seat=True, has_steer_drive=True,
        description="A 20-inch child-carrier e-bike with an empty front child seat (2.5 kg) and the paper's "
        "spring and motor on the steering axis; frame, rider and wheels are stated estimates "
        "(controller.bicycle.TODDLER_EBIKE_BASE), the toddler a 0.25 × 0.25 × 0.45 m box on the seat."),
}


def parameter_set(spec: str | Mapping[str, Any] | BicycleParameterSet) -> BicycleParameterSet:
    """A set by name, or a custom one from a mapping: {"bicycle": {25 benchmark names},
    "has_front_seat": bool = True, "has_steer_drive": bool = True}; a set already resolved is
    returned as it is. ValueError for anything else."""
    if isinstance(spec, BicycleParameterSet):
        return spec
    if isinstance(spec, str):
        if spec not in PARAMETER_SETS:
            raise ValueError(f"unknown parameter set {spec!r}; known: {sorted(PARAMETER_SETS)}")
        return PARAMETER_SETS[spec]
    unknown = set(spec) - {"bicycle", "has_front_seat", "has_steer_drive"}
    if unknown or "bicycle" not in spec:
        raise ValueError(f"a custom parameter set needs 'bicycle' and no other keys than has_front_seat, "
                         f"has_steer_drive; got {sorted(spec)}")
    flags = {k: spec.get(k, True) for k in ("has_front_seat", "has_steer_drive")}
    for k, value in flags.items():
        if not isinstance(value, bool):
            raise ValueError(f"{k} must be a boolean, got {value!r}")
    return BicycleParameterSet("custom", WhippleParameters.from_mapping(spec["bicycle"]), **flags,
                               description="A custom set given as JSON.")


def loaded_bicycle(pset: BicycleParameterSet, front_load_kg: float, load_ahead_of_axis_m: float | None = None,
                   load_height_m: float = TODDLER_COM_HEIGHT_M) -> WhippleParameters:
    """The set's bicycle with a toddler of `front_load_kg` (0…40 kg) lumped into its front frame."""
    if not (math.isfinite(front_load_kg) and 0.0 <= front_load_kg <= 40.0):
        raise ValueError(f"front_load_kg must be within 0…40 kg, got {front_load_kg!r}")
    if front_load_kg == 0.0:
        return pset.bicycle
    if not pset.has_front_seat:
        raise ValueError(f"parameter set {pset.name!r} has no front seat: front_load_kg must be 0")
    return lump_into_front_frame(pset.bicycle, toddler_body(front_load_kg, load_ahead_of_axis_m, load_height_m, pset.bicycle))


# --- canonical matrices -------------------------------------------------------------------------


@dataclass(frozen=True)
class Canonical:
    """M, C1, K0, K2 (2×2, SI: kg·m², kg·m²/m… as in Meijaard et al.) and g, with q = [φ, δ]."""

    M: Matrix
    C1: Matrix
    K0: Matrix
    K2: Matrix
    g: float = GRAVITY_M_S2

    def stiffness(self, speed_m_s: float) -> Matrix:
        return self.g * self.K0 + speed_m_s**2 * self.K2

    def damping(self, speed_m_s: float) -> Matrix:
        return speed_m_s * self.C1


def canonical(bike: WhippleParameters, g: float = GRAVITY_M_S2) -> Canonical:
    """The canonical matrices of `bike` by bicycleparameters (Meijaard et al. 2007, appendix A)."""
    from bicycleparameters.bicycle import benchmark_par_to_canonical  # lazy: the package imports matplotlib

    values = bike.as_dict()  # the library adds IRzz/IFzz to the dict it is given: hand it a copy
    values["g"] = g
    M, C1, K0, K2 = (np.asarray(m, dtype=float) for m in benchmark_par_to_canonical(values))
    return Canonical(M, C1, K0, K2, g)


def whipple_state_space(can: Canonical, speed_m_s: float) -> tuple[Matrix, Matrix]:
    """(A, B) of the 2-DOF benchmark: states [φ, δ, φ̇, δ̇], inputs [T_φ, T_δ]."""
    m_inv = np.linalg.inv(can.M)
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-m_inv @ can.stiffness(speed_m_s), -m_inv @ can.damping(speed_m_s)]])
    B = np.vstack([np.zeros((2, 2)), m_inv])
    return A, B


# --- the steering drive and the coupled model ----------------------------------------------------


@dataclass(frozen=True)
class SteerDrive:
    """The paper's handlebar–spring–motor model as it sits on the bicycle (all referred to the steer axis).

    Attributes:
        spring_stiffness_nm_per_rad: k between rotor and front frame, N·m/rad.
        motor: J_M, C_M, f_M of the rotor (Table I).
        steer_viscous_nms_per_rad: C_s of the steering bearing, N·m·s/rad.
        steer_coulomb_nm: f_s, the bearing's dry friction, N·m (simulation only).
    """

    spring_stiffness_nm_per_rad: float
    motor: AxisParams
    steer_viscous_nms_per_rad: float
    steer_coulomb_nm: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.spring_stiffness_nm_per_rad) and self.spring_stiffness_nm_per_rad > 0.0):
            raise ValueError(f"spring stiffness must be positive, got {self.spring_stiffness_nm_per_rad!r}")
        for name in ("steer_viscous_nms_per_rad", "steer_coulomb_nm"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0.0):
                raise ValueError(f"{name} must be ≥ 0, got {getattr(self, name)!r}")


def steer_drive(front_load_kg: float, spring: SpringType | str = SpringType.B) -> SteerDrive:
    """The drive of the toddler e-bike: Table I's motor, spring A or B, and the steering bearing's
    C and f for the load from `controller.params.handlebar_for_mass` (the inertia from there is not
    used: the bicycle model carries the front frame's inertia, see the module docstring)."""
    bearing = handlebar_for_mass(front_load_kg)
    return SteerDrive(SPRING_STIFFNESS_NM_PER_RAD[SpringType(spring)], TABLE_I_MOTOR,
                      bearing.viscous_nms_per_rad, bearing.coulomb_nm)


COUPLED_STATES = ("roll", "steer", "motor", "roll_rate", "steer_rate", "motor_rate")
COUPLED_INPUTS = ("motor_torque", "rider_torque", "roll_torque")


def coupled_state_space(can: Canonical, drive: SteerDrive, speed_m_s: float) -> tuple[Matrix, Matrix, Matrix]:
    """(A, B, C) of the bicycle with the drive (equations in the module docstring).

    States `COUPLED_STATES` [φ, δ, θ_M, φ̇, δ̇, θ̇_M] (rad, rad/s); inputs `COUPLED_INPUTS`
    [T_M, T_H, T_φ] (N·m); output θ_H = δ (rad), the handlebar encoder.
    """
    k = drive.spring_stiffness_nm_per_rad
    jm, cm = drive.motor.inertia_kgm2, drive.motor.viscous_nms_per_rad
    mass = np.zeros((3, 3))
    mass[:2, :2] = can.M
    mass[2, 2] = jm
    stiffness = np.zeros((3, 3))
    stiffness[:2, :2] = can.stiffness(speed_m_s)
    stiffness[1, 1] += k
    stiffness[1, 2] -= k
    stiffness[2, 1] -= k
    stiffness[2, 2] += k
    damping = np.zeros((3, 3))
    damping[:2, :2] = can.damping(speed_m_s)
    damping[1, 1] += drive.steer_viscous_nms_per_rad
    damping[2, 2] += cm
    forcing = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # [T_M, T_H, T_φ] → [φ, δ, θ_M]
    m_inv = np.linalg.inv(mass)
    A = np.block([[np.zeros((3, 3)), np.eye(3)], [-m_inv @ stiffness, -m_inv @ damping]])
    B = np.vstack([np.zeros((3, 3)), m_inv @ forcing])
    C = np.zeros((1, 6))
    C[0, 1] = 1.0
    return A, B, C


def assisted_closed_loop(can: Canonical, drive: SteerDrive, speed_m_s: float, config: AssistConfig,
                         discrete: bool, controller: tuple[Matrix, Matrix, Matrix, Matrix] | None = None) -> Matrix:
    """State matrix of bicycle + drive + assist controller (the law's T_M applied, unlimited).

    Continuous, or discrete as run (plant ZOH at config.dt_s, the controller's own discrete
    matrices: z-plane). `controller` may pass `controller_state_space(config, discrete)` computed
    once (it does not depend on the speed). The rider's torque T_H is the loop's input and does not
    enter the state matrix.
    """
    Ap, Bp, Cp = coupled_state_space(can, drive, speed_m_s)
    if discrete:
        Ap, Bp = zoh(Ap, Bp, config.dt_s)
    Ac, Bc, Cc, Dc = controller if controller is not None else controller_state_space(config, discrete=discrete)
    if abs(Dc[0, 1]) > 0.0:
        raise AssertionError("the controller must have no T_M feedthrough")
    bp_m = Bp[:, 0:1]
    law_x = np.hstack([Dc[0:1, 0:1] @ Cp, Cc[0:1, :]])  # T_M law as a function of [x_p, x_c]
    top = np.hstack([Ap, np.zeros((Ap.shape[0], Ac.shape[0]))])
    bottom = np.hstack([Bc[:, 0:1] @ Cp, Ac])
    return np.vstack([top, bottom]) + np.vstack([bp_m, Bc[:, 1:2]]) @ law_x


# --- eigenvalues against speed ----------------------------------------------------------------------


def continuous_eigenvalues(A: Matrix, discrete_dt_s: float | None = None) -> NDArray[np.complex128]:
    """Eigenvalues of A as s (rad/s), sorted by real then imaginary part; z-plane ones mapped by s = ln z / T."""
    eig = np.linalg.eigvals(A).astype(complex)
    if discrete_dt_s is not None:
        eig = np.log(eig) / discrete_dt_s
    return eig[np.lexsort((eig.imag, eig.real))]


@dataclass(frozen=True)
class BicycleModel:
    """What the eigen-analysis needs: a function speed → state matrix, and its time base.

    Attributes:
        state_matrix: v (m/s) → A (continuous) or Φ (discrete).
        dt_s: None for continuous, the sample period (s) for a discrete model.
    """

    state_matrix: Callable[[float], Matrix]
    dt_s: float | None = None

    def eigenvalues(self, speed_m_s: float) -> NDArray[np.complex128]:
        """The eigenvalues at `speed_m_s` as s (rad/s), sorted (`continuous_eigenvalues`); read-only.

        Memoised per speed: the weave, capsize and self-stable searches walk the same speed grid,
        and with an assist loop one evaluation is a ZOH and a 30-odd-state eigenproblem."""
        memo = self._eigenvalue_memo
        if speed_m_s not in memo:
            eig = continuous_eigenvalues(self.state_matrix(speed_m_s), self.dt_s)
            eig.setflags(write=False)
            memo[speed_m_s] = eig
        return memo[speed_m_s]

    @cached_property
    def _eigenvalue_memo(self) -> dict[float, NDArray[np.complex128]]:
        return {}

    @cached_property
    def rigid_modes(self) -> int:
        """How many eigenvalues sit at s = 0 whatever the speed (a neutral rigid-body mode such as a
        free integrator), counted at two unremarkable speeds; they never count as unstable."""
        return min(int(np.sum(np.abs(self.eigenvalues(v)) < RIGID_MODE_TOL)) for v in (1.2345, 7.8901))

    def moving_eigenvalues(self, speed_m_s: float) -> NDArray[np.complex128]:
        """The eigenvalues without the `rigid_modes` closest to s = 0 (an eigenvalue merely passing
        through 0, as the capsize mode does, is kept, so its crossing is found exactly)."""
        eig = self.eigenvalues(speed_m_s)
        return eig[np.argsort(np.abs(eig))[self.rigid_modes:]] if self.rigid_modes else eig


def bicycle_model(pset: BicycleParameterSet, front_load_kg: float = 0.0, assist: AssistConfig | None = None,
                  discrete: bool = False, spring: SpringType | str = SpringType.B,
                  load_ahead_of_axis_m: float | None = None) -> BicycleModel:
    """The model the analysis endpoint means: the bare 2-DOF Whipple bicycle for a set without a
    drive (the benchmark: 4 eigenvalues a speed); bicycle + spring + free motor (assist off) or + the
    assist law's closed loop (`assist` given) for a set with one. `discrete` applies to the
    assisted loop only (the loop as run at `assist.sample_hz`)."""
    can = canonical(loaded_bicycle(pset, front_load_kg, load_ahead_of_axis_m))
    if not pset.has_steer_drive:
        if assist is not None:
            raise ValueError(f"parameter set {pset.name!r} has no steering drive: no assist to close")
        return BicycleModel(lambda v: whipple_state_space(can, v)[0])
    drive = steer_drive(front_load_kg, spring)
    if assist is None:
        return BicycleModel(lambda v: coupled_state_space(can, drive, v)[0])
    ctrl = controller_state_space(assist, discrete=discrete)
    return BicycleModel(lambda v: assisted_closed_loop(can, drive, v, assist, discrete, ctrl),
                        assist.dt_s if discrete else None)


def _abscissa(model: BicycleModel, speed_m_s: float, which: str) -> float:
    """Largest real part (rad/s) among the model's moving (non-rigid) eigenvalues of one kind:
    "all", "oscillatory" (|Im| > OSCILLATORY_TOL) or "real"; −inf when there is none."""
    eig = model.moving_eigenvalues(speed_m_s)
    if which == "oscillatory":
        eig = eig[np.abs(eig.imag) > OSCILLATORY_TOL]
    elif which == "real":
        eig = eig[np.abs(eig.imag) <= OSCILLATORY_TOL]
    return float(eig.real.max()) if eig.size else -math.inf


def _crossings(f: Callable[[float], float], lo: float, hi: float, step: float) -> list[tuple[float, int]]:
    """Every zero of f on [lo, hi], bracketed on a grid of `step` and refined by Brent's method to
    machine precision: (speed, +1 if f rises through 0 else −1). Two crossings closer than `step`
    can hide each other (the grid is 0.05 m/s)."""
    grid = np.arange(lo, hi + 0.5 * step, step)
    values = [f(float(v)) for v in grid]
    out = []
    for a, b, fa, fb in zip(grid[:-1], grid[1:], values[:-1], values[1:]):
        if math.isfinite(fa) and math.isfinite(fb) and (fa < 0.0) != (fb < 0.0):
            root = brentq(f, float(a), float(b), xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=200)
            # a sign change across a jump (eigenvalues changing kind, e.g. a real pair turning
            # complex) is not a crossing of the imaginary axis: keep only true zeros
            if abs(f(root)) <= 1e-9 * (1.0 + max(abs(fa), abs(fb))):
                out.append((float(root), 1 if fb > fa else -1))
    return out


def weave_speed(model: BicycleModel, lo: float = 0.0, hi: float = SPEED_SEARCH_MAX_M_S) -> float | None:
    """Lowest speed (m/s) at which the oscillatory (weave) modes become stable: the largest real part
    among complex eigenvalues falls through 0. None if it never does in [lo, hi]."""
    falling = [v for v, d in _crossings(lambda v: _abscissa(model, v, "oscillatory"), lo, hi, SPEED_SEARCH_STEP_M_S) if d < 0]
    return falling[0] if falling else None


def capsize_speed(model: BicycleModel, lo: float = 0.0, hi: float = SPEED_SEARCH_MAX_M_S) -> float | None:
    """Lowest speed (m/s) at which a real (capsize) eigenvalue rises through 0. None if none in [lo, hi]."""
    rising = [v for v, d in _crossings(lambda v: _abscissa(model, v, "real"), lo, hi, SPEED_SEARCH_STEP_M_S) if d > 0]
    return rising[0] if rising else None


def self_stable_range(model: BicycleModel, lo: float = 0.0, hi: float = SPEED_SEARCH_MAX_M_S) -> tuple[float, float] | None:
    """The first speed interval (m/s) in [lo, hi] on which every non-rigid eigenvalue has a negative
    real part; its upper end is `hi` when the model stays stable up to the search limit. None if
    it is nowhere stable."""
    f = lambda v: _abscissa(model, v, "all")  # noqa: E731
    if f(lo) < 0.0:
        start = lo
    else:
        falling = [v for v, d in _crossings(f, lo, hi, SPEED_SEARCH_STEP_M_S) if d < 0]
        if not falling:
            return None
        start = falling[0]
    rising = [v for v, d in _crossings(f, start + 1e-9, hi, SPEED_SEARCH_STEP_M_S) if d > 0]
    return (start, rising[0] if rising else hi)


def bicycle_analysis(parameter_set_spec: str | Mapping[str, Any] | BicycleParameterSet, front_load_kg: float,
                     speeds_m_s: Sequence[float], assist: AssistConfig | None = None, discrete: bool = True,
                     spring: SpringType | str = SpringType.B) -> dict[str, Any]:
    """The analysis endpoint's answer: eigenvalues against speed and the characteristic speeds.

    {"speeds_m_s", "eigenvalues": float array (speeds × modes × 2) of [re, im] (rad/s, each speed's
     sorted by re then im; `.tolist()` is the JSON form), "weave_speed_m_s", "capsize_speed_m_s",
     "self_stable_range_m_s": [lo, hi] | None, "search_max_m_s": the upper end of the root search}.
    The eigenvalues are an array, not nested lists, because a cache of answers (the server keeps
    them) holds 16 bytes a value instead of ≈ 70.
    """
    for v in speeds_m_s:
        if not (math.isfinite(v) and 0.0 <= v <= SPEED_SEARCH_MAX_M_S):
            raise ValueError(f"speeds must be within 0…{SPEED_SEARCH_MAX_M_S} m/s, got {v!r}")
    model = bicycle_model(parameter_set(parameter_set_spec), front_load_kg, assist, discrete, spring)
    stable = self_stable_range(model)
    eig = np.array([model.eigenvalues(float(v)) for v in speeds_m_s], dtype=complex)
    return {
        "speeds_m_s": [float(v) for v in speeds_m_s],
        "eigenvalues": np.stack([eig.real, eig.imag], axis=-1),
        "weave_speed_m_s": weave_speed(model),
        "capsize_speed_m_s": capsize_speed(model),
        "self_stable_range_m_s": list(stable) if stable else None,
        "search_max_m_s": SPEED_SEARCH_MAX_M_S,
    }
