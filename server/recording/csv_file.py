"""The per-run CSV: one row per tick, header = `FIELDS`, written beside the MCAP by the same
writer thread; and `export_csv` to regenerate it from an MCAP file.

Floats are written with ``repr`` (Python's shortest exact form), so reading them back with
``float`` gives the same bits; NaN is ``nan`` and ±inf are ``inf``/``-inf`` (unlike the MCAP
JSON, which has no inf). A last line without its newline is a crash's torn write and is dropped
by `read_csv_rows`.
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from collections.abc import Sequence

import numpy as np

from controller.telemetry import FIELDS
from server.recording.mcap import read_mcap


class CsvSink:
    """The per-run CSV: header = `FIELDS`, floats as ``repr`` (exact), NaN as ``nan``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fh = open(path, "w", newline="", buffering=1 << 20)  # bytes reach the OS at flush()
        self._csv = csv.writer(self._fh, lineterminator="\n")
        self._csv.writerow(FIELDS)
        self.flush()

    def tick(self, row: Sequence[float | None]) -> None:
        """Append one row."""
        self._csv.writerow([math.nan if v is None else float(v) for v in row])

    def ticks(self, rows: np.ndarray) -> None:
        """Append a block of rows ((n, len(FIELDS)) float array), as `tick` each row."""
        self._csv.writerows(rows.tolist())

    def flush(self) -> None:
        """Push buffered rows to the OS."""
        self._fh.flush()

    @property
    def bytes_flushed(self) -> int:
        """File size after the last flush, bytes."""
        return self._fh.tell()

    def close(self) -> None:
        """Flush, fsync, close."""
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()


def read_csv_rows(path: Path | str) -> np.ndarray:
    """Rows of a per-run CSV as an (n, len(FIELDS)) float64 array.

    A last line without its newline (the process died mid-write) is dropped, so what is
    returned is exactly the complete rows.
    """
    text = Path(path).read_text()
    lines = text.split("\n")
    if lines and lines[-1] != "":
        lines = lines[:-1]  # incomplete last line
    rows = list(csv.reader(lines))
    if not rows or tuple(rows[0]) != FIELDS:
        raise ValueError(f"{path}: header is not {FIELDS}")
    body = [r for r in rows[1:] if r]
    if not body:
        return np.empty((0, len(FIELDS)))
    return np.array([[float(v) for v in r] for r in body], dtype=np.float64)


def export_csv(mcap_path: Path | str, csv_path: Path | str) -> int:
    """Regenerate the per-run CSV from an MCAP recording (also a truncated one). Returns rows written."""
    rows = read_mcap(mcap_path).rows
    with open(csv_path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(FIELDS)
        w.writerows(rows.tolist())  # tolist() gives Python floats → repr → exact
    return int(rows.shape[0])
