"""The 3D scene of the bike's front: frame, fork, wheel, handlebar, child seat and torque arrows.

Frames (viser's default +Z up): x forward, y to the rider's left, z up; metres.

    /bike                 rolls about x by the IMU roll angle (when finite)
      /bike/frame/*       head tube, down tube, top tube (fixed)
      /bike/steer         on the head tube, z along the steering axis (tilted back by the rake)
        /bike/steer/turn  turns about the steering axis by θ_H
          fork, wheel, stem, handlebar, grips, child seat, toddler, torque arrows

The torques are drawn as arrows at the grips, tangential to the turn, so their direction
shows the sense of the torque about the steering axis and their length its size
(`ARROW_M_PER_NM`, clamped to `ARROW_MAX_M`): rider torque T_H (blue) at the left grip,
assist torque T_M (orange; red while the safe state is active) at the right grip.
Nothing here starts a thread; `BikeScene.update` is called by the view at display rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import viser

from controller.params import LOAD_RADIUS_M

RAKE_RAD = math.radians(20.0)
"""Steering axis tilt back from vertical (head angle 70°), rad."""
WHEEL_RADIUS_M = 0.254
"""20-inch wheel, m (typical of child-seat city bikes)."""
HEAD_CENTRE_M = (0.0, 0.0, 0.78)
"""Centre of the head tube in /bike, m."""
FORK_OFFSET_M = 0.045
"""Fork offset (rake) of the hub ahead of the steering axis, m."""
GRIP_HALF_SPAN_M = 0.30
"""Steering axis to each grip, m."""
ARROW_M_PER_NM = 0.08
"""Arrow length per N·m of torque, m/(N·m)."""
ARROW_MAX_M = 0.45
"""Longest arrow drawn, m (larger torques are clamped; the GUI shows the number)."""
ARROW_MIN_M = 0.002
"""Arrows shorter than this are drawn at this length (a zero-length arrow is degenerate), m."""
ARROW_STEP_M = 0.001
"""Arrow lengths are rounded to this step, m (0.0125 N·m; invisible): an arrow whose rounded
length did not change is not re-sent (viser skips an unchanged `points` array)."""
TODDLER_REFERENCE_KG = 10.0
"""Mass the toddler model is drawn at scale 1 for, kg (the paper's 10 kg load)."""

SHADOWS = False
"""Cast/receive shadows: off — they cost a weak client (phone, software WebGL) most of its frame time.
Also applied to viser's default lights, whose shadow maps are rendered on every frame otherwise
(even with no object casting a shadow)."""

RIDER_COLOUR = (40, 110, 230)
ASSIST_COLOUR = (245, 140, 20)
SAFE_COLOUR = (220, 30, 30)


def quat_axis_angle(axis: tuple[float, float, float], angle_rad: float) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation by `angle_rad` about `axis`."""
    ax = np.asarray(axis, dtype=float)
    ax = ax / np.linalg.norm(ax)
    s = math.sin(angle_rad / 2.0)
    return (math.cos(angle_rad / 2.0), float(ax[0] * s), float(ax[1] * s), float(ax[2] * s))


_X_TO_Y_CYL = quat_axis_angle((1.0, 0.0, 0.0), math.pi / 2)
"""Turns a viser cylinder (axis local z) to lie along y."""


def _grip_arrow(y_m: float, torque_nm: float, sign: float, z_m: float) -> np.ndarray:
    """One arrow at a grip (x, y, z in the turn frame) for a torque about the steering axis.

    A force F_x at lateral offset y gives τ_z = −y·F_x, so the arrow points along
    x with sign −sign(y·τ); `sign` flips the convention for the opposite grip.
    """
    length = min(ARROW_MAX_M, abs(torque_nm) * ARROW_M_PER_NM) if math.isfinite(torque_nm) else 0.0
    length = max(round(length / ARROW_STEP_M) * ARROW_STEP_M, ARROW_MIN_M)
    direction = -math.copysign(1.0, y_m * torque_nm if torque_nm != 0 else y_m) * sign
    start = np.array([-0.08, y_m, z_m])
    end = start + np.array([direction * length, 0.0, 0.0])
    return np.stack([start, end])[None, :, :].astype(np.float32)


@dataclass
class ScenePose:
    """What the scene shows for one displayed frame.

    Attributes:
        theta_h_rad: handlebar angle, rad.
        roll_rad: bike roll, rad (NaN when the backend has no IMU: drawn upright).
        rider_torque_nm: T_H, N·m (the sensor if present, else the estimate).
        assist_torque_nm: T_M applied, N·m.
        safe: safe state active.
    """

    theta_h_rad: float
    roll_rad: float
    rider_torque_nm: float
    assist_torque_nm: float
    safe: bool


class BikeScene:
    """Builds the scene once on a viser server and moves it per frame."""

    def __init__(self, server: viser.ViserServer) -> None:
        s = server.scene
        self._server = server
        s.set_up_direction("+z")
        s.configure_default_lights(enabled=True, cast_shadow=SHADOWS)
        s.add_grid("/ground", width=3.0, height=3.0, cell_size=0.25, position=(0.0, 0.0, 0.0))
        self._bike = s.add_frame("/bike", show_axes=False)
        grey = (90, 90, 100)
        hx, hy, hz = HEAD_CENTRE_M
        # Frame tubes, drawn as thin boxes from the head tube back towards the seat.
        self._tube(s, "/bike/frame/down_tube", (hx, hy, hz - 0.08), (-0.55, 0.0, 0.30), 0.045, grey)
        self._tube(s, "/bike/frame/top_tube", (hx, hy, hz + 0.05), (-0.55, 0.0, 0.62), 0.035, grey)
        s.add_cylinder(
            "/bike/frame/head_tube",
            radius=0.03,
            height=0.18,
            color=grey,
            position=HEAD_CENTRE_M,
            wxyz=quat_axis_angle((0.0, 1.0, 0.0), -RAKE_RAD),
            cast_shadow=SHADOWS,
            receive_shadow=SHADOWS,
        )
        s.add_frame(
            "/bike/steer",
            show_axes=False,
            position=HEAD_CENTRE_M,
            wxyz=quat_axis_angle((0.0, 1.0, 0.0), -RAKE_RAD),
        )
        self._turn = s.add_frame("/bike/steer/turn", show_axes=False)
        # Fork: length so the hub sits at wheel-radius height with the bike upright.
        fork_len = (hz - WHEEL_RADIUS_M + FORK_OFFSET_M * math.sin(RAKE_RAD)) / math.cos(RAKE_RAD)
        hub = (FORK_OFFSET_M, 0.0, -fork_len)
        silver = (170, 170, 180)
        for side in (1.0, -1.0):
            self._tube(s, f"/bike/steer/turn/fork_{'l' if side > 0 else 'r'}", (0.0, side * 0.055, -0.08), (hub[0], side * 0.055, hub[2]), 0.022, silver)
        s.add_cylinder(
            "/bike/steer/turn/wheel/tyre",
            radius=WHEEL_RADIUS_M,
            height=0.04,
            color=(30, 30, 30),
            radial_segments=48,
            position=hub,
            wxyz=_X_TO_Y_CYL,
            cast_shadow=SHADOWS,
            receive_shadow=SHADOWS,
        )
        s.add_cylinder(
            "/bike/steer/turn/wheel/rim",
            radius=WHEEL_RADIUS_M * 0.85,
            height=0.045,
            color=(200, 200, 210),
            radial_segments=48,
            position=hub,
            wxyz=_X_TO_Y_CYL,
            cast_shadow=SHADOWS,
            receive_shadow=SHADOWS,
        )
        # A spoke-like bar so the wheel's turn is visible from above.
        s.add_box("/bike/steer/turn/wheel/mark", color=(230, 60, 60), dimensions=(2 * WHEEL_RADIUS_M * 0.8, 0.05, 0.02), position=hub, cast_shadow=SHADOWS, receive_shadow=SHADOWS)
        # Stem and handlebar.
        bar_z = 0.22
        self._tube(s, "/bike/steer/turn/stem", (0.0, 0.0, 0.0), (-0.06, 0.0, bar_z), 0.028, grey)
        s.add_cylinder(
            "/bike/steer/turn/handlebar",
            radius=0.014,
            height=2 * GRIP_HALF_SPAN_M,
            color=(60, 60, 60),
            position=(-0.08, 0.0, bar_z),
            wxyz=_X_TO_Y_CYL,
            cast_shadow=SHADOWS,
            receive_shadow=SHADOWS,
        )
        for side in (1.0, -1.0):
            s.add_cylinder(
                f"/bike/steer/turn/grip_{'l' if side > 0 else 'r'}",
                radius=0.02,
                height=0.11,
                color=RIDER_COLOUR if side > 0 else ASSIST_COLOUR,
                position=(-0.08, side * (GRIP_HALF_SPAN_M - 0.05), bar_z),
                wxyz=_X_TO_Y_CYL,
                cast_shadow=SHADOWS,
                receive_shadow=SHADOWS,
            )
        # Child seat ahead of the bar; the load's centre at LOAD_RADIUS_M from the axis.
        seat_x = LOAD_RADIUS_M
        s.add_box("/bike/steer/turn/seat/base", color=(240, 200, 60), dimensions=(0.28, 0.30, 0.04), position=(seat_x, 0.0, 0.08), cast_shadow=SHADOWS, receive_shadow=SHADOWS)
        s.add_box("/bike/steer/turn/seat/back", color=(240, 200, 60), dimensions=(0.04, 0.30, 0.30), position=(seat_x + 0.14, 0.0, 0.23), cast_shadow=SHADOWS, receive_shadow=SHADOWS)
        self._toddler = s.add_frame("/bike/steer/turn/seat/toddler", show_axes=False, position=(seat_x, 0.0, 0.10))
        s.add_box("/bike/steer/turn/seat/toddler/body", color=(120, 190, 120), dimensions=(0.14, 0.20, 0.26), position=(0.02, 0.0, 0.15), cast_shadow=SHADOWS, receive_shadow=SHADOWS)
        s.add_icosphere("/bike/steer/turn/seat/toddler/head", radius=0.08, color=(250, 210, 180), position=(0.02, 0.0, 0.36), cast_shadow=SHADOWS, receive_shadow=SHADOWS)
        self._rider_arrow = s.add_arrows(
            "/bike/steer/turn/rider_torque",
            points=_grip_arrow(GRIP_HALF_SPAN_M, 0.0, 1.0, bar_z + 0.05),
            colors=RIDER_COLOUR,
            shaft_radius=0.012,
            head_radius=0.03,
            head_length=0.05,
        )
        self._assist_arrow = s.add_arrows(
            "/bike/steer/turn/assist_torque",
            points=_grip_arrow(-GRIP_HALF_SPAN_M, 0.0, 1.0, bar_z + 0.05),
            colors=ASSIST_COLOUR,
            shaft_radius=0.012,
            head_radius=0.03,
            head_length=0.05,
        )
        # Static legends at the grips (they turn with the bar; no per-frame traffic).
        s.add_label("/bike/steer/turn/rider_label", "rider T_H", position=(-0.08, GRIP_HALF_SPAN_M, bar_z + 0.12), font_screen_scale=0.8, anchor="bottom-center")
        s.add_label("/bike/steer/turn/assist_label", "assist T_M", position=(-0.08, -GRIP_HALF_SPAN_M, bar_z + 0.12), font_screen_scale=0.8, anchor="bottom-center")
        self._bar_z = bar_z
        self._safe: bool | None = None
        self._mass_kg: float | None = None

    @staticmethod
    def _tube(
        s: viser.SceneApi,
        name: str,
        a: tuple[float, float, float],
        b: tuple[float, float, float],
        radius_m: float,
        colour: tuple[int, int, int],
    ) -> None:
        """A cylinder from point `a` to point `b` (m) of radius `radius_m`."""
        pa, pb = np.asarray(a, float), np.asarray(b, float)
        d = pb - pa
        length = float(np.linalg.norm(d))
        z = np.array([0.0, 0.0, 1.0])
        axis = np.cross(z, d)
        if np.linalg.norm(axis) < 1e-9:
            wxyz = (1.0, 0.0, 0.0, 0.0)
        else:
            wxyz = quat_axis_angle(tuple(axis), math.acos(float(np.dot(z, d)) / length))
        s.add_cylinder(name, radius=radius_m, height=length, color=colour, position=tuple((pa + pb) / 2), wxyz=wxyz, cast_shadow=SHADOWS, receive_shadow=SHADOWS)

    def set_load(self, mass_kg: float | None) -> None:
        """Show the toddler scaled to the seat mass, kg (hidden when None or 0)."""
        if mass_kg == self._mass_kg:
            return
        self._mass_kg = mass_kg
        if mass_kg is None or not math.isfinite(mass_kg) or mass_kg <= 0.0:
            self._toddler.visible = False
            return
        self._toddler.visible = True
        self._toddler.scale = float((mass_kg / TODDLER_REFERENCE_KG) ** (1.0 / 3.0))

    def update(self, pose: ScenePose) -> None:
        """Move the scene to `pose` (call inside `server.atomic()`)."""
        self._turn.wxyz = quat_axis_angle((0.0, 0.0, 1.0), pose.theta_h_rad if math.isfinite(pose.theta_h_rad) else 0.0)
        roll = pose.roll_rad if math.isfinite(pose.roll_rad) else 0.0
        self._bike.wxyz = quat_axis_angle((1.0, 0.0, 0.0), roll)
        z = self._bar_z + 0.05
        self._rider_arrow.points = _grip_arrow(GRIP_HALF_SPAN_M, pose.rider_torque_nm, 1.0, z)
        self._assist_arrow.points = _grip_arrow(-GRIP_HALF_SPAN_M, pose.assist_torque_nm, 1.0, z)
        if pose.safe != self._safe:
            self._safe = pose.safe
            self._assist_arrow.colors = np.asarray(SAFE_COLOUR if pose.safe else ASSIST_COLOUR, dtype=np.uint8)
