"""The committed result files and README's headline table: the table is exactly what
``results/headline.py`` makes from the files, so a figure edited by hand in the README (or a
result file changed without regenerating the README) fails here."""
from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEADLINE = ROOT / "results" / "headline.py"


def headline_module():
    spec = importlib.util.spec_from_file_location("headline", HEADLINE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_headline(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """``python results/headline.py ARGS`` from ``cwd`` (not the repository: paths must not depend on it)."""
    return subprocess.run([sys.executable, str(HEADLINE), *args], check=False, capture_output=True, text=True, cwd=cwd,
                          timeout=60)


def copy_sources(root: Path) -> Path:
    """The result files the table reads, copied under ``root`` (the same relative paths)."""
    for rel in headline_module().SOURCES.values():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(ROOT / rel, root / rel)
    return root


def test_readme_headline_table_is_the_one_made_from_the_result_files(tmp_path):
    r = run_headline("--check", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert text.count("<!-- headline:begin -->") == 1 and text.count("<!-- headline:end -->") == 1
    block = text.split("<!-- headline:begin -->\n")[1].split("<!-- headline:end -->")[0]
    assert block == headline_module().table(ROOT)
    assert "| Long-tail suite: mAP / LT-mAP" in block and block.count("\n") == 11  # header, rule, nine claims


def test_a_hand_edited_figure_fails_the_check_and_a_rewrite_restores_it(tmp_path):
    committed = (ROOT / "README.md").read_text(encoding="utf-8")
    m = json.loads((ROOT / "results" / "longtail_shipped.json").read_text(encoding="utf-8"))
    hm = headline_module()
    shown = f"{hm.with_interval(m, 'map', m['map'])} / {hm.with_interval(m, 'lt_map', m['lt_map'])} (NDS"
    assert shown in committed
    readme = tmp_path / "README.md"
    edited = shown.replace(f"{100 * m['map']:.1f}", f"{100 * m['map'] + 0.5:.1f}", 1)
    assert edited != shown
    readme.write_text(committed.replace(shown, edited), encoding="utf-8")
    r = run_headline("--check", "--readme", str(readme), cwd=tmp_path)
    assert r.returncode == 1 and "differs from the result files" in r.stderr
    assert f"+| Long-tail suite: mAP / LT-mAP (paper: CARLA-LongTail, adaptive) | 71.4 / 56.8 | {shown}" in r.stderr
    assert run_headline("--readme", str(readme), cwd=tmp_path).returncode == 0
    assert readme.read_text(encoding="utf-8") == committed  # only the block changed back
    assert run_headline("--check", "--readme", str(readme), cwd=tmp_path).returncode == 0


def test_a_changed_result_file_fails_the_check_and_its_intervals_appear(tmp_path):
    root = copy_sources(tmp_path / "repo")
    shipped = root / "results" / "longtail_shipped.json"
    m = json.loads(shipped.read_text(encoding="utf-8"))
    m["map"] = 0.2
    m["intervals"] = {"map": {"value": 0.2, "low": 0.171, "high": 0.2349}, "occ_track": {"hope": {"low": 0.25, "high": 0.75}}}
    shipped.write_text(json.dumps(m), encoding="utf-8")
    r = run_headline("--check", "--root", str(root), cwd=tmp_path)
    assert r.returncode == 1
    table = headline_module().table(root)
    # Only mAP and the HOPE tracker's Occ-Track have intervals now; the other figures show none.
    assert f"| 20.0 (17.1–23.5) / {100 * m['lt_map']:.1f} (NDS {100 * m['nds']:.1f}; embedded long-tail suite) |" in table
    hope = m["occlusion"]["hope"]
    occ = f"{100 * hope['occ_track']:.1f}".removesuffix(".0")
    assert f"{occ} % ({hope['successes']}/{hope['events']} events, 95 % interval 25–75 %) vs 0 % (greedy and Kalman)" in table
    # Another result file: the routing benchmark's highway row.
    routing = root / "benchmarks" / "results" / "routing.json"
    r = json.loads(routing.read_text(encoding="utf-8"))
    r["families"]["highway"]["latency_cut"] = 0.45
    r["families"]["highway"]["gflops_cut"] = 0.6
    routing.write_text(json.dumps(r), encoding="utf-8")
    assert "−60 % GFLOPs, −45 % latency (1 thread)" in headline_module().table(root)


def test_a_readme_without_markers_or_a_missing_file_is_refused(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# no table here\n", encoding="utf-8")
    r = run_headline("--check", "--readme", str(readme), cwd=tmp_path)
    assert r.returncode != 0 and "headline:begin" in r.stderr
    root = copy_sources(tmp_path / "repo")
    (root / "benchmarks" / "results" / "scaling_v10.json").unlink()
    with pytest.raises(SystemExit, match="scaling_v10.json not found"):
        headline_module().table(root)
