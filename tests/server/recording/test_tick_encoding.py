"""The tick encoding of recordings and captures: the batch path (`encode_ticks`) writes exactly
the bytes of the per-row path (`encode_tick`), for finite rows and for rows holding NaN/±inf, and
both decode back to the row (non-finite → NaN, the JSON null)."""

from __future__ import annotations

import json
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from controller.telemetry import FIELDS
from server.recording.mcap import decode_tick, encode_tick, encode_ticks

ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=200, deadline=None)
@given(hnp.arrays(np.float64, st.tuples(st.integers(0, 6), st.just(len(FIELDS))), elements=ANY_FLOAT))
def test_batch_encoding_is_the_per_row_bytes(rows: np.ndarray) -> None:
    batch = encode_ticks(rows)
    assert batch == [encode_tick(row) for row in rows.tolist()]
    for row, data in zip(rows.tolist(), batch):
        msg = json.loads(data)  # strict JSON: no NaN/Infinity tokens
        assert list(msg) == list(FIELDS)
        back = decode_tick(data)
        for v, w in zip(row, back):
            assert (math.isnan(w) if not math.isfinite(v) else w == v)


def test_a_safe_state_row_is_valid_json() -> None:
    """What a capture of a safe-state entry holds: NaN columns (no estimate, no sample) next to ±inf."""
    row = np.zeros((1, len(FIELDS)))
    row[0, 1], row[0, 2], row[0, -1] = math.nan, math.inf, -math.inf
    data = encode_ticks(row)[0]
    msg = json.loads(data, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    assert msg[FIELDS[1]] is None and msg[FIELDS[2]] is None and msg[FIELDS[-1]] is None
    assert data == encode_tick(row[0])
