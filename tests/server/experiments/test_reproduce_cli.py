"""`powersteer reproduce` writes the Figs 13–15 PNGs and the CSV data behind them."""

import csv
import json
from pathlib import Path

import numpy as np

from server import reproduce


def test_reproduce_writes_figures_and_data(tmp_path: Path) -> None:
    out = tmp_path / "rep"
    assert reproduce.main(["reproduce", "--out", str(out), "--duration-s", "4"]) == 0
    for name in ("fig13_bode.png", "fig14_angle.png", "fig15_torque.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out / "fig14_15_simulation.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4000  # 4 s at 1 ms, one row per tick
    t = np.array([float(r["t_s"]) for r in rows])
    np.testing.assert_allclose(np.diff(t), 1e-3, rtol=1e-9)
    assert all(np.isfinite(float(r["theta_assisted_rad"])) for r in rows)
    with open(out / "fig13_bode.csv") as fh:
        bode = list(csv.DictReader(fh))
    # The ideal handlebar is the lightest: more angle per N·m than the loaded one at every f.
    assert all(float(r["ideal_mag_db"]) > float(r["with_mass_mag_db"]) for r in bode)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stability"]["discrete"]["stable"] is True  # the default ω_c
    th = summary["highest_stable_omega_c_hz"]
    assert th["A"]["discrete"] < th["B"]["discrete"]  # the softer spring resonates lower
    assert summary["config"]["omega_c_hz"] < th["A"]["discrete"]


def test_reproduce_at_the_papers_cutoff_reports_it_unstable(tmp_path: Path) -> None:
    out = tmp_path / "rep25"
    assert reproduce.main(["reproduce", "--out", str(out), "--duration-s", "2", "--omega-c-hz", "25"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stability"]["discrete"]["stable"] is False
    assert summary["stability"]["continuous"]["stable"] is False
