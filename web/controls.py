"""The per-client tuning panel of the live view: config mirror, apply, e-stop, token gate.

Each browser tab gets its own panel (viser `client.gui`), so a token entered in one tab
unlocks writes in that tab only. The controls mirror the loop's config: a value the user
has not touched follows the loop (a PATCH over REST shows up within a display frame); a
value the user edited stays as a pending edit, marked as such, until Apply sends the edits
through `source.request_config_change` / `request_sim_change` (the same guarded path as
REST) or Revert drops them. Number fields are never applied per keystroke: typing "25"
passes through "2", and each intermediate value would be a real change of the loop.

E-stop and reset are writes too and follow the same token rule as POST /api/estop.
A refusal (the stability guard's, a validation error's: its `.detail`) is shown in the panel verbatim.
"""

from __future__ import annotations

import json
import math
import threading
from dataclasses import dataclass
from typing import Any, Protocol
from collections.abc import Callable

import viser


TokenCheck = Callable[["str | None", str], "str | None"]
"""(token or None, who) → None when that client may write, else why not (shown in its panel)."""


@dataclass(frozen=True)
class ViewChoices:
    """What the dropdowns offer (the server's own names: assist modes, springs, rider profiles)."""

    modes: tuple[str, ...]
    springs: tuple[str, ...]
    rider_profiles: tuple[str, ...]


class ViewSource(Protocol):
    """What the view needs of the loop (the server's `LoopClient` is one): snapshots and the
    same guarded requests as the REST API; the refusals it raises carry a `.detail`."""

    def config_snapshot(self) -> dict[str, Any]: ...
    def sim_snapshot(self) -> dict[str, Any] | None: ...
    def status_snapshot(self) -> dict[str, Any]: ...
    def request_config_change(self, changes: dict[str, Any], force: bool = False, who: str = ...) -> dict[str, Any]: ...
    def request_sim_change(self, changes: dict[str, Any], who: str = ...) -> dict[str, Any]: ...
    def estop(self, cause: str) -> Any: ...
    def reset(self, who: str = ...) -> Any: ...
    def preview_change(self, changes: dict[str, Any]) -> tuple[Any, Any]:
        """(config, verdict): the verdict has `.stable` and `.describe()`, as the guard will judge it."""
        ...


def describe_refusal(exc: BaseException) -> str:
    """Human-readable text of a refused change (`ChangeRefused.detail` or the exception)."""
    detail = getattr(exc, "detail", None)
    if detail is None:
        text = str(exc) or type(exc).__name__
    elif isinstance(detail, str):
        text = detail
    elif isinstance(detail, dict):
        parts = [str(detail.get(k)) for k in ("message", "detail", "reason", "error") if detail.get(k)]
        rest = {k: v for k, v in detail.items() if k not in ("message", "detail", "reason", "error")}
        if rest:
            parts.append(json.dumps(rest, default=str))
        text = " — ".join(parts) if parts else json.dumps(detail, default=str)
    else:
        text = json.dumps(detail, default=str)
    return text


@dataclass
class _Field:
    """One mirrored setting: its GUI handle, where it lives and the value last mirrored."""

    key: str
    source: str  # "config" or "sim"
    handle: Any
    shown: Any = None

    def edited(self) -> bool:
        return not _same(self.handle.value, self.shown)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-9)
    return a == b


class ClientControls:
    """The panel of one client. Thread-safe `refresh` is called by the view's thread."""

    def __init__(
        self,
        client: viser.ClientHandle,
        source: ViewSource,
        choices: ViewChoices,
        token_required: bool,
        token_check: TokenCheck,
        order: float = 1.0,
    ) -> None:
        self._client = client
        self._who = f"live view client {client.client_id}"
        self._source = source
        self._token_check = token_check
        self._lock = threading.Lock()
        gui = client.gui
        config = source.config_snapshot()
        sim = source.sim_snapshot()
        self.estop_button = gui.add_button("E-STOP", color="red", icon=viser.Icon.HAND_STOP, order=order - 0.5)
        self.estop_button.on_click(self._on_estop)
        with gui.add_folder("Tuning", order=order):
            self.token = gui.add_text("token", "", hint="Bearer token; writes stay disabled until it matches", visible=token_required)
            self.unlock_button = gui.add_button("Unlock", icon=viser.Icon.LOCK_OPEN, visible=token_required)
            self.lock_note = gui.add_markdown("", visible=token_required)
            self.omega_c = gui.add_number("ω_c (Hz)", float(config.get("omega_c_hz", 8.0)), min=0.5, max=200.0, step=0.1)
            springs = choices.springs
            self.spring = gui.add_dropdown("spring", springs, initial_value=str(config.get("spring")) if config.get("spring") in springs else springs[-1])
            mode = str(config.get("assist_mode", "dob"))
            self.mode = gui.add_dropdown("mode", choices.modes, initial_value=mode if mode in choices.modes else choices.modes[0])
            self.gain = gui.add_number("gain K_p", float(config.get("proportional_gain", 1.0)), min=0.0, max=20.0, step=0.05)
            self.fields: list[_Field] = [
                _Field("omega_c_hz", "config", self.omega_c, self.omega_c.value),
                _Field("spring", "config", self.spring, self.spring.value),
                _Field("assist_mode", "config", self.mode, self.mode.value),
                _Field("proportional_gain", "config", self.gain, self.gain.value),
            ]
            self.mass: Any = None
            self.profile: Any = None
            if sim is not None:
                self.mass = gui.add_number("sim mass (kg)", float(sim.get("mass_kg", 10.0)), min=0.0, max=40.0, step=0.5)
                profiles = choices.rider_profiles
                current = str(sim.get("rider_profile", profiles[0]))
                if current not in profiles:
                    profiles = (current, *profiles)
                self.profile = gui.add_dropdown("rider profile", profiles, initial_value=current)
                self.fields += [
                    _Field("mass_kg", "sim", self.mass, self.mass.value),
                    _Field("rider_profile", "sim", self.profile, self.profile.value),
                ]
            self.pending_note = gui.add_markdown("")
            self.preview_md = gui.add_markdown("")
            self.apply_button = gui.add_button("Apply", color="green", icon=viser.Icon.CHECK)
            self.revert_button = gui.add_button("Revert", icon=viser.Icon.ARROW_BACK_UP)
            self.reset_button = gui.add_button("Reset (leave safe state)", icon=viser.Icon.REFRESH)
            self.message = gui.add_markdown("")
        self.apply_button.on_click(self._on_apply)
        self.revert_button.on_click(self._on_revert)
        self.reset_button.on_click(self._on_reset)
        # the token is checked when Unlock is pressed, not per keystroke: a wrong one counts
        # against this client's free attempts (server.api.auth.FailedAttempts; the right one always passes)
        self.unlock_button.on_click(lambda _e: self._update_lock(self.token.value or None))
        for f in self.fields:
            if f.source == "config":
                f.handle.on_update(self._on_edit)
        self._preview_timer: threading.Timer | None = None
        self._writes_ok = False
        self._update_lock(None)

    # --- access ---------------------------------------------------------------------------

    def _update_lock(self, token: str | None) -> None:
        refusal = self._token_check(token, self._who)
        ok = refusal is None
        self._writes_ok = ok
        for f in self.fields:
            f.handle.disabled = not ok
        for b in (self.estop_button, self.apply_button, self.revert_button, self.reset_button):
            b.disabled = not ok
        if self.token.visible:
            self.lock_note.content = "writes enabled" if ok else f"*{refusal}*"

    # --- mirroring ------------------------------------------------------------------------

    def refresh(self, config: dict[str, Any], sim: dict[str, Any] | None) -> None:
        """Mirror the loop's values into untouched controls (display thread)."""
        with self._lock:
            pending = []
            for f in self.fields:
                src = config if f.source == "config" else (sim or {})
                if f.key not in src:
                    continue
                value = _coerce(f.handle.value, src[f.key])
                if f.edited():
                    pending.append(f.key)
                    f.shown = value  # keep the edit; remember what the loop has now
                    continue
                if not _same(value, f.shown):
                    options = getattr(f.handle, "options", None)
                    if options is not None and value not in options:
                        f.handle.options = (*options, value)
                    f.shown = value
                    f.handle.value = value
            note = ("*pending:* " + ", ".join(pending) + " — press Apply") if pending else ""
            if self.pending_note.content != note:
                self.pending_note.content = note

    # --- analysis of a pending edit, before Apply ---------------------------------------

    def _on_edit(self, event: Any) -> None:
        if getattr(event, "client", None) is None:
            return  # set by refresh(), not by the user
        if self._preview_timer is not None:
            self._preview_timer.cancel()
        self._preview_timer = threading.Timer(PREVIEW_DEBOUNCE_S, self._preview)
        self._preview_timer.daemon = True
        self._preview_timer.start()

    def _preview(self) -> None:
        """Stability of the edited config (as the guard will judge it) into `preview_md`."""
        with self._lock:
            changes = {f.key: f.handle.value for f in self.fields if f.source == "config" and f.edited()}
        self.preview_md.content = preview_text(self._source, changes)

    # --- actions --------------------------------------------------------------------------

    def _on_apply(self, _event: Any) -> None:
        if not self._writes_ok:
            self.message.content = "**Refused:** token required"
            return
        with self._lock:
            config_changes = {f.key: f.handle.value for f in self.fields if f.source == "config" and f.edited()}
            sim_changes = {f.key: f.handle.value for f in self.fields if f.source == "sim" and f.edited()}
        if not config_changes and not sim_changes:
            self.message.content = "nothing to apply"
            return
        try:
            if sim_changes:
                self._source.request_sim_change(sim_changes, who=self._who)
            if config_changes:
                self._source.request_config_change(config_changes, who=self._who)
        except Exception as exc:  # noqa: BLE001 - a refusal (guard, validation, loop unavailable) is shown
            self.message.content = f"**Refused:** {describe_refusal(exc)}"
            self._revert_fields()
            self.preview_md.content = ""
            return
        applied = ", ".join(f"{k} = {v}" for k, v in {**config_changes, **sim_changes}.items())
        self.message.content = f"applied {applied}"
        self._accept_fields()
        self.preview_md.content = ""

    def _accept_fields(self) -> None:
        with self._lock:
            for f in self.fields:
                f.shown = f.handle.value

    def _revert_fields(self) -> None:
        config = self._source.config_snapshot()
        sim = self._source.sim_snapshot()
        with self._lock:
            for f in self.fields:
                src = config if f.source == "config" else (sim or {})
                if f.key in src:
                    f.shown = _coerce(f.handle.value, src[f.key])
                    f.handle.value = f.shown

    def _on_revert(self, _event: Any) -> None:
        self._revert_fields()
        self.preview_md.content = ""
        self.message.content = "reverted to the running values"

    def _on_estop(self, _event: Any) -> None:
        # Same rule as POST /api/estop: a write, so it needs the token when one is required
        # (a stranger on the network must not be able to drop the assist mid-ride either;
        # the reasons: server/api/auth.py, "The e-stop needs the token too").
        if not self._writes_ok:
            self.message.content = "**Refused:** token required"
            return
        try:
            self._source.estop(f"e-stop from the {self._who}")
            self.message.content = "**E-STOP** — safe state latched; Reset to resume"
        except Exception as exc:  # noqa: BLE001 - any refusal is shown to the person, none may break the view
            self.message.content = f"**E-stop failed:** {describe_refusal(exc)}"

    def _on_reset(self, _event: Any) -> None:
        if not self._writes_ok:
            self.message.content = "**Refused:** token required"
            return
        try:
            self._source.reset(self._who)
            self.message.content = "reset: safe state cleared"
        except Exception as exc:  # noqa: BLE001 - any refusal is shown to the person, none may break the view
            self.message.content = f"**Reset refused:** {describe_refusal(exc)}"


PREVIEW_DEBOUNCE_S = 0.4
"""Quiet time after the last edit before the pending config is analysed, s."""


def preview_text(source: ViewSource, changes: dict[str, Any]) -> str:
    """Markdown verdict of the discrete closed loop with `changes` applied ("" when none).

    Uses the loop client's own preview (its validation and the guard's analysis), so it agrees
    with the guard that will judge Apply.
    """
    if not changes:
        return ""
    try:
        _, report = source.preview_change(changes)
    except Exception as exc:  # noqa: BLE001 - an invalid edit (or a failed analysis) is shown, never raised
        return f"*pending change invalid:* {describe_refusal(exc)}"
    if report.stable:
        return f"pending change: **stable** ({report.describe()})"
    return f"pending change: **UNSTABLE** — {report.describe()}; Apply will be refused"


def _coerce(current: Any, value: Any) -> Any:
    """`value` in the type of the control's current value (float for numbers, str for dropdowns)."""
    if isinstance(current, (float, int)):
        try:
            return float(value)
        except (TypeError, ValueError):
            return current
    return str(value)
