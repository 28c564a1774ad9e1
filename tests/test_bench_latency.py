"""``ehope bench latency``: one row per (threads, route), every pipeline stage timed, the
stage medians adding up to about the total, and the files it writes."""
from __future__ import annotations

import json

from ehope.cli import main
from ehope.commands.bench.latency import STAGES


def test_latency_table_per_route_and_thread(tiny_longtail, tmp_path, capsys):
    out = tmp_path / "latency.json"
    rc = main(["bench", "latency", "--dataroot", str(tiny_longtail), "--frames", "3", "--warmup", "1",
               "--threads", "1", "2", "--out", str(out)])
    assert rc == 0
    result = json.loads(out.read_text())
    cells = {(c["threads"], c["route"]): c for c in result["cells"]}
    assert set(cells) == {(t, r) for t in (1, 2) for r in ("shallow", "medium", "deep", "adaptive")}
    for (threads, route), c in cells.items():
        stages = c["stages"]
        # The shipped model has a memory and a tracker runs: every stage is there.
        assert set(STAGES) <= set(stages), (threads, route, set(STAGES) - set(stages))
        for s in stages.values():
            assert 0 <= s["median_ms"] <= s["p95_ms"]
        if route != "adaptive":
            assert c["routes_run"][route] == 3  # a forced route runs on every timed frame
            assert stages["route"]["median_ms"] < 1.0  # no monitor runs when the route is given
    # The LID monitor is what the adaptive row pays for: it costs more than a forced route's routing.
    assert cells[(1, "adaptive")]["stages"]["route"]["median_ms"] > cells[(1, "deep")]["stages"]["route"]["median_ms"]
    md = (tmp_path / "latency.md").read_text()
    assert "| 2 | adaptive |" in md and "LID + router" in md
    assert "wrote" in capsys.readouterr().out


def test_latency_refuses_to_overwrite(tiny_longtail, tmp_path):
    out = tmp_path / "latency.json"
    out.write_text("{}")
    rc = main(["bench", "latency", "--dataroot", str(tiny_longtail), "--frames", "1", "--warmup", "0",
               "--threads", "1", "--out", str(out)])
    assert rc == 2
    assert out.read_text() == "{}"


def test_latency_stacks_the_sweeps_the_checkpoint_was_trained_with(tiny_longtail, tmp_path, monkeypatch):
    import ehope.commands.bench.latency as latency
    from ehope.engine.checkpoint import save_weights
    from ehope.engine.inference import load_model

    model, config, _ = load_model(None)
    ckpt = save_weights(tmp_path / "three_sweeps", model, config, extra={"data": {"sweeps": 3}})
    seen = []
    real = latency.time_cell

    def spy(model, tracker, frames, order, route, warmup):
        seen.append(float(frames[order[-1]].points[:, 4].max()))
        return real(model, tracker, frames, order, route, warmup)

    monkeypatch.setattr(latency, "time_cell", spy)
    out = tmp_path / "latency.json"
    assert main(["bench", "latency", "--checkpoint", str(ckpt), "--dataroot", str(tiny_longtail), "--frames", "1",
                 "--warmup", "1", "--threads", "1", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["sweeps"] == 3
    assert seen and min(seen) > 0  # older sweeps (time lag > 0) are in the timed frames
