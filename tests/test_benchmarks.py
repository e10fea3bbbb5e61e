"""The benchmark scripts run (tiny sizes); their figures are measured, never asserted here."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_benchmark_smoke(tmp_path):
    out = tmp_path / "r.json"
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks" / "run.py"),
        "--smoke",
        "--json",
        str(out),
        "--plot",
        str(tmp_path / "s.png"),
    ]
    run = subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=600)
    assert "Table 2" in run.stdout and "naive / HJM" in run.stdout
    data = json.loads(out.read_text())
    assert data["table2"][0]["hjm_ms"] and data["table3"][0]["hjm"]["right_wrist"]["mean_3d"] >= 0
    assert (tmp_path / "s.png").stat().st_size > 0
