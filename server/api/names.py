"""The names the API accepts, as pydantic Literal types, derived from the controller's enums
(controller.assist.AssistMode, controller.params.SpringType, controller.qfilter.QVariant), so a
mode or spring is defined in one place and the OpenAPI schema lists exactly what is accepted."""

from __future__ import annotations

from typing import Literal

from controller.assist import AssistMode
from controller.params import SpringType
from controller.qfilter import QVariant

MODES: tuple[str, ...] = tuple(m.value for m in AssistMode)
SPRINGS: tuple[str, ...] = tuple(s.value for s in SpringType)
Q_VARIANTS: tuple[str, ...] = tuple(q.value for q in QVariant)

ModeName = Literal[MODES]  # type: ignore[valid-type]
StandstillModeName = Literal[tuple(m for m in MODES if m != AssistMode.BICYCLE.value)]  # type: ignore[valid-type]
SpringName = Literal[SPRINGS]  # type: ignore[valid-type]
QVariantName = Literal[Q_VARIANTS]  # type: ignore[valid-type]
SpringOrCustom = Literal[(*SPRINGS, "custom")]  # type: ignore[valid-type]
