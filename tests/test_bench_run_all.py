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


def test_run_all_skips_routing_without_the_demo_data(tmp_path, capsys, monkeypatch):
    import benchmarks.run_all as run_all

    monkeypatch.setattr(run_all, "DEMO_DATA", tmp_path / "no-demo-yet")
    assert main(["--only", "routing", "--out", str(tmp_path)]) == 0
    assert "[skip] routing" in capsys.readouterr().out


def test_run_all_refuses_bad_folders(tmp_path, capsys):
    from benchmarks.run_all import RECORDED

    assert main(["--only", "lid", "--out", str(RECORDED)]) == 2
    assert "recorded results folder" in capsys.readouterr().err
    assert main(["--only", "routing", "--routing-dataroot", str(tmp_path / "typo"), "--out", str(tmp_path)]) == 2
    assert "not a folder" in capsys.readouterr().err
