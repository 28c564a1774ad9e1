"""``make bench`` (benchmarks/run_all.py): runs the chosen benchmarks into its own folder."""
from __future__ import annotations

import json

from benchmarks.run_all import main


def test_run_all_quick_writes_every_chosen_benchmark(tmp_path, capsys):
    assert main(["--quick", "--only", "lid", "scaling", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "lid.json").read_text())
    assert (tmp_path / "scaling.csv").is_file() and (tmp_path / "scaling.png").is_file()
    out = capsys.readouterr().out
    assert "lid         ok" in out and "scaling     ok" in out
    # A second run refreshes its own folder instead of refusing.
    assert main(["--quick", "--only", "lid", "--out", str(tmp_path)]) == 0


def test_run_all_skips_routing_without_its_data_set(tmp_path, capsys):
    missing = tmp_path / "no-such-dataroot"
    assert main(["--only", "routing", "--routing-dataroot", str(missing), "--out", str(tmp_path)]) == 0
    assert "[skip] routing" in capsys.readouterr().out
