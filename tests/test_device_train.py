"""``benchmarks/device_train.py``, the prepared GPU training (docs/training.md, "GPU training"):
run on the CPU with a tiny world, it trains until its budget, stops the trainer with SIGTERM
(which saves a resumable snapshot) and brings back that snapshot and its record, never more
files than the device tool returns and never touching the tree's runs/."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "device_train.py"
MAX_FILES_BACK = 8


@pytest.mark.slow
def test_a_run_stopped_by_its_budget_brings_back_a_resumable_snapshot(tmp_path):
    out, work = tmp_path / "out", tmp_path / "work"
    runs_before = sorted(p.name for p in (ROOT / "runs").iterdir()) if (ROOT / "runs").is_dir() else []
    cmd = [sys.executable, str(SCRIPT), "--device", "cpu", "--fresh", "--budget-s", "60", "--reserve-s", "15",
           "--num-workers", "0", "--recipes", "ehope_tiny_v2_detector", "--out", str(out), "--work", str(work),
           "--wheels", str(tmp_path / "no_wheels"), "--sim-args", "--scenes 2 --frames 12 --beams 16 --azimuth-steps 360"]
    res = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=240, env={
        "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert res.returncode == 0, res.stdout + res.stderr
    summary = json.loads((out / "device_train.json").read_text())
    status = {s["name"]: s["status"] for s in summary["steps"]}
    assert status == {"setup": "ok", "simulate": "ok", "gt-database": "ok", "train ehope_tiny_v2_detector": "stopped"}
    back = sorted(p.name for p in out.iterdir())
    assert len(back) <= MAX_FILES_BACK
    reached = summary["reached"]["ehope_tiny_v2_detector"]
    assert not reached["finished"] and reached["step"] >= 1
    stem = f"ehope_tiny_v2_detector.last.step-{reached['step']:08d}"
    assert {f"{stem}.safetensors", f"{stem}.json", f"{stem}.state.safetensors",
            "ehope_tiny_v2_detector.log.jsonl"} <= set(back)
    assert sorted(p.name for p in (ROOT / "runs").iterdir()) == runs_before if runs_before else True


def test_bad_options_are_refused_in_one_line(tmp_path):
    res = subprocess.run([sys.executable, str(SCRIPT), "--reserve-s", "1", "--out", str(tmp_path)],
                         check=False, capture_output=True, text=True)
    assert res.returncode == 2 and "--reserve-s" in res.stderr.strip().splitlines()[-1]
