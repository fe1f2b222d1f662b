"""Smoke test of benchmarks/read_motions.py: it runs at its --quick size and writes the documented JSON (no timing asserted)."""
import json
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_read_motions_quick(tmp_path):
    out = tmp_path / "read_motions.json"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "read_motions.py"), "--quick", "--json", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "clips/s" in proc.stdout
    result = json.loads(out.read_text())
    assert result["config"]["clips"] == 10
    assert set(result["results"]) == {"read_hdf5", "from_hdf5", "dm_control loader", "from_trajectories"}
    assert all(math.isfinite(r["seconds"]) and r["seconds"] > 0 for r in result["results"].values())
