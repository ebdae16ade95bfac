"""The live viser view: 3-D bike front, strip charts, readouts, status and per-client controls.

`start_view(source, host=…, port=…, choices=…, token_required=…, token_check=…, access_check=…)` starts a
`viser.ViserServer` (same host as the REST server) and one display thread. The view gets
what it needs passed in: the loop client (`web.controls.ViewSource`, with its telemetry
ring), the names the dropdowns offer, and the write-access rule; it imports nothing of the
server. The display thread — never the 1 kHz loop
thread — wakes at `TICK_HZ` and

* every tick at `SCENE_HZ`: moves the scene to the newest telemetry row and updates the
  numeric readouts (one `server.atomic()` batch, then `server.flush()`);
* at `CHART_HZ`: folds the telemetry rows written since the last frame into the min/max
  strips (`web.charts.MinMaxStrip`, O(new rows)) and pushes the decimated window to the
  uPlot charts as float32 (only when new rows arrived, so a stopped loop costs no traffic);
* polls `source.config_snapshot()` / `sim_snapshot()` at display rate so a REST change shows
  in every client's panel, and `status_snapshot()` at `STATUS_HZ`.

Traffic per client is bounded by construction and dominated by the charts: viser sends
numpy arrays raw (uncompressed) after the zstd-compressed msgpack, so each chart update is
(x + series) × 2·`n_buckets` × 4 bytes — 8 arrays × 400 points × 4 B = 12.8 kB per frame
for the three charts, 128 kB/s at 10 Hz — plus ≈ 15 kB/s of scene/readout updates at
SCENE_HZ. viser coalesces superseded updates of the same property for a slow client.

`viser_camera_message()` is the first message a browser sends on the view's websocket (the camera);
a raw websocket client standing for a browser tab sends it too.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from typing import Any

import numpy as np
import viser
import viser.uplot

from controller.telemetry import FIELDS
from web.charts import DEFAULT_BUCKETS, MinMaxStrip, for_display
from web.access import AccessCheck, gated_viser
from web.controls import ClientControls, TokenCheck, ViewChoices, ViewSource
from web.scene import BikeScene, ScenePose

log = logging.getLogger(__name__)

TICK_HZ = 60.0
"""Wake-up rate of the display thread, Hz."""
SCENE_HZ = 30.0
"""Scene and readout update rate, Hz."""
CHART_HZ = 10.0
"""Strip-chart update rate, Hz: a 10 s window over ≈ 300 px moves 3 px per update. The
charts are ≈ 90 % of the bytes (see the module docstring), so this rate sets the traffic;
the scene and the readouts stay at SCENE_HZ, which sets the sample-to-screen lag."""
CHART_DTYPE = np.float32
"""Wire dtype of the chart arrays (viser's own `data` setter would send float64: 2× the
bytes for digits no chart of a few hundred pixels can show)."""
STATUS_HZ = 4.0
"""Status poll rate, Hz."""
DEFAULT_WINDOW_S = 10.0
"""Initial strip-chart window, s."""
MAX_WINDOW_S = 60.0
"""Longest window the user may choose, s (longer than the ring: it fills as it runs)."""

_IDX = {name: i for i, name in enumerate(FIELDS)}

CHARTS: tuple[tuple[str, tuple[tuple[str, str, str, float], ...]], ...] = (
    # title, ((field, legend label, colour, scale to display units), ...)
    ("handlebar angle θ_H (deg)", (("theta_h_rad", "θ_H (deg)", "#2a6fdb", 180.0 / math.pi),)),
    (
        "rider torque (N·m)",
        (
            ("rider_torque_nm", "T_H measured", "#2a6fdb", 1.0),
            ("rider_torque_est_nm", "T̂_H estimated", "#d6336c", 1.0),
        ),
    ),
    (
        "assist torque (N·m)",
        (
            ("assist_torque_nm", "T_M applied", "#f08c00", 1.0),
            ("assist_cmd_nm", "T_M command", "#868e96", 1.0),
        ),
    ),
)


def set_chart_data(chart: viser.GuiUplotHandle, data: tuple[np.ndarray, ...]) -> None:
    """Replace the data of a uPlot chart, sent as `CHART_DTYPE` arrays.

    `GuiUplotHandle.data = …` casts every array to float64 (the `GuiUplotProps.data` type
    hint), and viser ships arrays raw, so that doubles the chart bytes on the wire. The viser
    client decodes each binary buffer by its dtype (`Float32Array` for ``<f4``) and uPlot
    draws typed arrays, so this stores the float32 tuple and queues the same
    `GuiUpdateMessage` the property setter would (viser 1.1's `_impl.props` /
    `_queue_update`). Without those hooks (another viser) it falls back to the property.
    The arrays are fresh copies: the queued message must not alias a buffer reused later.
    """
    arrays = tuple(np.array(a, dtype=CHART_DTYPE) for a in data)
    impl = getattr(chart, "_impl", None)
    queue = getattr(chart, "_queue_update", None)
    if impl is None or queue is None or getattr(impl, "removed", True) or not hasattr(impl, "props"):
        chart.data = arrays  # type: ignore[assignment]  # viser types it float64; it ships any dtype raw
        return
    impl.props.data = arrays
    queue("data", arrays)


def _fmt(value: float, digits: int = 3) -> str:
    return f"{value:+.{digits}f}" if math.isfinite(value) else "—"


class LiveView:
    """A running viser view bound to one loop; `stop()` ends it.

    Args:
        source: the loop (see `web.controls.ViewSource`; plus `.telemetry`, its ring).
        host: bind address of the viser server.
        port: its port (0: any free one; see `port`).
        choices: what the dropdowns offer.
        token_required: whether writes need the token.
        token_check: (token, who) → None when that client may write, else why not (web.controls.TokenCheck).
        access_check: the server's Host/Origin rule for the view's page and websocket (web.access).
        n_buckets: min/max buckets per chart.
    """

    def __init__(
        self,
        source: Any,
        host: str,
        port: int,
        choices: ViewChoices,
        token_required: bool,
        token_check: TokenCheck,
        access_check: AccessCheck | None = None,
        n_buckets: int = DEFAULT_BUCKETS,
    ) -> None:
        self.source: ViewSource = source
        self._choices = choices
        self._ring = source.telemetry
        self._token_required = token_required
        self._token_check = token_check
        self._n_buckets = n_buckets
        gate = gated_viser(access_check) if access_check is not None else contextlib.nullcontext()
        with gate:
            self.server = viser.ViserServer(host=host, port=port, label="power steering — live view", verbose=False)
        self.server.gui.configure_theme(control_width="large", show_logo=False, show_share_button=False)
        self.scene = BikeScene(self.server)
        self._clients: dict[int, ClientControls] = {}
        self._clients_lock = threading.Lock()
        self._build_global_gui()
        self._sample_hz = float(self.source.config_snapshot().get("sample_hz", 1000.0))
        self._strips: list[MinMaxStrip] = []
        self._next_index = 0
        self._window_request = float(self.window.value)
        self._reset_strips(self._window_request)
        self.frames = 0
        """Display frames sent (scene updates), for tests and benchmarks."""
        self.chart_frames = 0
        """Chart updates sent."""
        self.last_sample_t_s = math.nan
        """t_s of the newest sample shown, s."""
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="viser-view", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        """Port the viser server actually listens on."""
        return int(self.server.get_port())

    @property
    def host(self) -> str:
        """Address the viser server is bound to."""
        return str(self.server.get_host())

    # --- GUI --------------------------------------------------------------------------

    def _build_global_gui(self) -> None:
        gui = self.server.gui
        # t_s is simulated time with the sim backend, the backend's own clock otherwise.
        time_label = "sim time (s)" if self.source.sim_snapshot() is not None else "backend time (s)"
        with gui.add_folder("Live", order=0.0):
            self.readouts: dict[str, viser.GuiTextHandle] = {
                "t_s": gui.add_text(time_label, "—", disabled=True),
                "theta_h": gui.add_text("θ_H (deg)", "—", disabled=True),
                "rider": gui.add_text("T_H rider (N·m)", "—", disabled=True),
                "rider_est": gui.add_text("T̂_H est. (N·m)", "—", disabled=True),
                "assist": gui.add_text("T_M assist (N·m)", "—", disabled=True),
                "roll": gui.add_text("roll (deg)", "—", disabled=True),
            }
        with gui.add_folder("Status", order=2.0):
            self.status_md = gui.add_markdown("…")
            self.events_md = gui.add_markdown("")
        with gui.add_folder("Charts", order=3.0):
            self.window = gui.add_slider("window (s)", min=1.0, max=MAX_WINDOW_S, step=1.0, initial_value=DEFAULT_WINDOW_S)
            self.pause = gui.add_checkbox("pause charts", False)
            self.charts: list[viser.GuiUplotHandle] = []
            for title, series in CHARTS:
                n = 2 * self._n_buckets
                data = (np.linspace(-DEFAULT_WINDOW_S, 0.0, n), *[np.zeros(n) for _ in series])
                self.charts.append(
                    gui.add_uplot(
                        data,
                        (
                            viser.uplot.Series(label="t (s)"),
                            *[viser.uplot.Series(label=label, stroke=colour, width=1.25) for _, label, colour, _ in series],
                        ),
                        title=title,
                        scales={"x": viser.uplot.Scale(time=False, range=(-DEFAULT_WINDOW_S, 0.0))},
                        legend=viser.uplot.Legend(show=True),
                        aspect=2.0,
                    )
                )
        self.window.on_update(lambda e: self._on_window(float(e.target.value)))

    def _on_window(self, window_s: float) -> None:
        """Slider callback (viser's thread): the display thread rebuilds the strips, s."""
        self._window_request = window_s

    def _reset_strips(self, window_s: float) -> None:
        """New strips for `window_s`, back-filled from what the ring still holds."""
        self._strips = [MinMaxStrip(len(series), window_s, self._sample_hz, self._n_buckets) for _, series in CHARTS]
        self._window_s = window_s
        block = self._ring.last(int(window_s * self._sample_hz) + 1)
        self._next_index = self._ring.count
        if block is not None:
            self._push(block.data)
            self._next_index = block.first_index + len(block)
        for chart in self.charts:
            chart.scales = {"x": viser.uplot.Scale(time=False, range=(-window_s, 0.0))}

    def _push(self, data: dict[str, np.ndarray]) -> None:
        """Fold telemetry columns (`Window.data`) into the strips, in display units."""
        t = data["t_s"]
        for strip, (_, series) in zip(self._strips, CHARTS):
            strip.push(t, np.stack([data[f] * k for f, _, _, k in series], axis=1))

    def _on_connect(self, client: viser.ClientHandle) -> None:
        client.camera.position = (1.6, 1.3, 1.2)
        client.camera.look_at = (0.0, 0.0, 0.55)
        controls = ClientControls(client, self.source, self._choices, self._token_required, self._token_check, order=1.0)
        with self._clients_lock:
            self._clients[client.client_id] = controls

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._clients_lock:
            self._clients.pop(client.client_id, None)

    # --- display thread ---------------------------------------------------------------

    def _run(self) -> None:
        period = 1.0 / TICK_HZ
        next_t = time.perf_counter()
        last = {"scene": 0.0, "chart": 0.0, "status": 0.0}
        while not self._stop.is_set():
            now = time.perf_counter()
            try:
                # flush(): send the batch now instead of after viser's 1/60 s window
                # (that window would add up to 17 ms to the sample-to-screen lag).
                # With nobody watching only the strips are kept current (so a client that
                # connects sees the whole window at once): building and serialising frames for
                # no one cost the loop thread ~1 % of its deadlines through the interpreter
                # lock (benchmarks/loop_under_load.py, idle server: 190 vs 23 overruns in 20 s).
                watched = bool(self.server.get_clients())  # connected, whether or not its controls are built yet
                if watched and now - last["scene"] >= 1.0 / SCENE_HZ - 1e-3:
                    last["scene"] = now
                    if self._scene_frame():
                        self.server.flush()
                if now - last["chart"] >= 1.0 / CHART_HZ - 1e-3:
                    last["chart"] = now
                    if self._chart_frame(send=watched):
                        self.server.flush()
                if watched and now - last["status"] >= 1.0 / STATUS_HZ - 1e-3:
                    last["status"] = now
                    self._status_frame()
            except Exception:
                log.exception("live view frame failed")
            next_t += period
            delay = next_t - time.perf_counter()
            if delay < 0:
                next_t = time.perf_counter()
                delay = 0.0
            self._stop.wait(delay)

    def _scene_frame(self) -> bool:
        """Scene and readouts to the newest row; True when something was queued."""
        row = self._ring.latest()
        config = self.source.config_snapshot()
        sim = self.source.sim_snapshot()
        with self._clients_lock:
            clients = list(self._clients.values())
        for c in clients:
            c.refresh(config, sim)
        if row is None:
            return False
        rider = row["rider_torque_nm"] if math.isfinite(row["rider_torque_nm"]) else row["rider_torque_est_nm"]
        with self.server.atomic():
            self.scene.set_load(float(sim["mass_kg"]) if sim and isinstance(sim.get("mass_kg"), (int, float)) else None)
            self.scene.update(
                ScenePose(
                    theta_h_rad=row["theta_h_rad"],
                    roll_rad=row["roll_rad"],
                    rider_torque_nm=rider,
                    assist_torque_nm=row["assist_torque_nm"],
                    safe=row["safe_state"] >= 0.5,
                )
            )
            r = self.readouts
            # ignore[misc]: viser 1.1 defines the `value` setter apart from its getter, which mypy
            # reads as a read-only property; it is writable (the setter syncs the clients)
            r["t_s"].value = f"{row['t_s']:.2f}"  # type: ignore[misc]
            r["theta_h"].value = _fmt(math.degrees(row["theta_h_rad"]), 2)  # type: ignore[misc]
            r["rider"].value = _fmt(row["rider_torque_nm"])  # type: ignore[misc]
            r["rider_est"].value = _fmt(row["rider_torque_est_nm"])  # type: ignore[misc]
            r["assist"].value = _fmt(row["assist_torque_nm"])  # type: ignore[misc]
            r["roll"].value = _fmt(math.degrees(row["roll_rad"]), 2)  # type: ignore[misc]
        self.last_sample_t_s = row["t_s"]
        self.frames += 1
        return True

    def _chart_frame(self, send: bool = True) -> bool:
        """New rows into the strips and, if `send` and not paused, the windows to the charts; True when sent."""
        requested = self._window_request
        if requested != self._window_s:
            self._reset_strips(requested)
        sample_hz = float(self.source.config_snapshot().get("sample_hz", self._sample_hz))
        if sample_hz != self._sample_hz:
            self._sample_hz = sample_hz
            self._reset_strips(self._window_s)
        block = self._ring.since(self._next_index)
        if block is None:
            return False
        self._push(block.data)
        self._next_index = block.first_index + len(block)
        if self.pause.value or not send:
            return False
        t_now = float(block.data["t_s"][-1])
        with self.server.atomic():
            for chart, strip in zip(self.charts, self._strips):
                t, v = strip.points()
                if len(t) < 2:
                    continue
                set_chart_data(chart, (t - t_now, *[for_display(v[:, i]) for i in range(v.shape[1])]))
        self.chart_frames += 1
        return True

    def _status_frame(self) -> None:
        status = self.source.status_snapshot()
        safety = status.get("safety") or {}
        safe = bool(safety.get("safe_state"))
        cause = safety.get("cause")
        detail = safety.get("detail") or ""
        recent = (status.get("timing") or {}).get("recent") or {}
        rate = recent.get("rate_hz")
        lines = [
            f"**{'SAFE STATE' if safe else 'assisting'}**"
            + (f" — cause: `{cause}`" + (f" ({detail})" if detail else "") if safe else ""),
            f"backend **{status.get('backend', '?')}** · loop {rate:.1f} Hz" if isinstance(rate, (int, float)) else
            f"backend **{status.get('backend', '?')}** · loop rate —",
            f"overruns {status.get('overruns', '—')}"
            + (f" (recent {recent.get('overruns')})" if recent.get("overruns") is not None else ""),
        ]
        text = "  \n".join(lines)
        if self.status_md.content != text:
            self.status_md.content = text
        events = status.get("events") or []
        ev_lines = []
        for ev in events[-6:][::-1]:
            t = ev.get("t")
            stamp = time.strftime("%H:%M:%S", time.localtime(t)) if isinstance(t, (int, float)) else "?"
            ev_lines.append(f"`{stamp}` {ev.get('kind', '')} {ev.get('cause') or ''} {ev.get('detail') or ''}".strip())
        ev_text = ("**events**  \n" + "  \n".join(ev_lines)) if ev_lines else ""
        if self.events_md.content != ev_text:
            self.events_md.content = ev_text

    def stop(self) -> None:
        """Stop the display thread and the viser server (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.server.stop()


def start_view(source: Any, *, host: str, port: int, choices: ViewChoices, token_required: bool,
               token_check: TokenCheck, access_check: AccessCheck) -> LiveView:
    """Start the live view of `source` on host:port; `.port` is where it listens, `.stop()` ends it."""
    return LiveView(source, host=host, port=port, choices=choices, token_required=token_required,
                    token_check=token_check, access_check=access_check)


def viser_camera_message() -> bytes:
    """What a browser sends first on the view's websocket: its camera (a viser `ViewerCameraMessage`).

    viser counts a client as connected (get_clients, on_client_connect, per-client controls) only
    after this message, so a raw websocket client that stands for a browser tab must send it: the
    view's tests (tests/web) and the benchmarks' view clients (benchmarks/serve_load.py,
    benchmarks/view_traffic.py) do.
    """
    import msgspec
    from viser._messages import ViewerCameraMessage

    message = ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(1.6, 1.3, 1.2), fov=1.0, near=0.01, far=100.0,
        image_height=900, image_width=1280, look_at=(0.0, 0.0, 0.55), up_direction=(0.0, 0.0, 1.0),
    )
    return msgspec.msgpack.encode(message.as_serializable_dict())
