"""Bad input breaks nothing: a table of hand-made bad inputs, each answered by a one-line error.

Every case of ``CASES`` builds one bad input in a temporary folder (a copy of a tiny
v1.0-mini-like dataroot, a point file, a checkpoint, an option, an environment variable)
and runs the library function or command that reads it. Its verdict is OK only when the
run ends in an ``ehope.errors`` exception (or, for the CLI, exit code 2 with one line on
stderr) whose message names the thing (``match``) — never a traceback, a hang (``TIMEOUT_S``)
or a silent answer. A few cases run the real CLI in a subprocess; the rest call in-process.
The hypothesis tests at the end throw random bytes and values at the same boundaries.

``python tests/test_fuzz_inputs.py`` prints every verdict and the one-line summary; under
pytest each case is one test and the last test prints the summary line.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ehope.errors import EhopeError
from ehope.io import OutputExistsError

TIMEOUT_S = 20  # per case: a run still going after this is a hang
VERSION = "v1.0-mini"
SHIPPED = Path(__file__).resolve().parents[1] / "ehope" / "resources" / "weights" / "ehope_tiny"


@dataclass(frozen=True)
class Case:
    name: str
    area: str
    run: Callable[[Path, Path], object]  # (tmp folder, intact dataroot to copy) -> raises, or a CliResult
    match: str  # what the one-line error must name (regex)


@dataclass(frozen=True)
class CliResult:
    rc: int
    stderr: str


# ---------------------------------------------------------------------------- helpers


def _copy(base: Path, tmp: Path) -> Path:
    root = tmp / "root"
    shutil.copytree(base, root)
    return root


def _edit(root: Path, table: str, fn) -> None:
    path = root / VERSION / f"{table}.json"
    path.write_text(json.dumps(fn(json.loads(path.read_text()))))


def _set(index, key, value):
    def fn(records):
        records[index][key] = value
        return records
    return fn


def _read_all(root: Path) -> None:
    from ehope.data import NuScenesFrames

    frames = NuScenesFrames(root, VERSION)
    for i in range(len(frames)):
        frames[i]


def table_case(name: str, table: str, fn, match: str, reader=_read_all) -> Case:
    def run(tmp, base):
        root = _copy(base, tmp)
        _edit(root, table, fn)
        reader(root)
    return Case(name, "tables", run, match)


def _summary(root: Path) -> None:
    from ehope.data.summary import summarize_dataset

    summarize_dataset(root, VERSION)


def _cycle(records):
    """The last sample's next is the first, and the first's prev the last: a consistent loop."""
    first, last = records[0], records[-1]
    last["next"], first["prev"] = first["token"], last["token"]
    return records


def _first_sweep_to(path_of):
    def run(tmp, base):
        root = _copy(base, tmp)
        outside = tmp / "outside.pcd.bin"
        np.zeros((50, 5), np.float32).tofile(outside)
        _edit(root, "sample_data", _set(0, "filename", path_of(root, outside)))
        _read_all(root)
    return run


def _npy_case(name: str, make, match: str) -> Case:
    def run(tmp, base):
        from ehope.data.frames import read_frame_file

        path = tmp / "frame.npy"
        make(path)
        read_frame_file(path)
    return Case(name, "points", run, match)


def _npy_header(path: Path, shape, dtype="<f4", data: bytes = b"") -> None:
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, {"descr": dtype, "fortran_order": False, "shape": shape})
        fh.write(data)


def _sparse(path: Path, size: int) -> Path:
    with open(path, "wb") as fh:
        fh.truncate(size)
    return path


def _pcd_case(name: str, size: int, match: str) -> Case:
    def run(tmp, base):
        from ehope.data.points import load_pcd_bin

        load_pcd_bin(_sparse(tmp / "frame.pcd.bin", size))
    return Case(name, "points", run, match)


def _summary_sparse(tmp, base):
    root = _copy(base, tmp)
    rel = json.loads((root / VERSION / "sample_data.json").read_text())[0]["filename"]
    _sparse(root / rel, 100 * 2**30)
    _summary(root)


def _checkpoint_case(name: str, edit, match: str) -> Case:
    def run(tmp, base):
        from ehope.engine.inference import load_model

        shutil.copy(SHIPPED.with_suffix(".safetensors"), tmp / "m.safetensors")
        meta = json.loads(SHIPPED.with_suffix(".json").read_text())
        edit(meta["config"])
        (tmp / "m.json").write_text(json.dumps(meta))
        load_model(tmp / "m.safetensors")
    return Case(name, "checkpoint", run, match)


def _resumable_with(state_bytes: Callable[[Path], bytes]):
    """A checkpoint ``last`` whose step-1 snapshot has the given state file."""
    def run(tmp, base):
        import torch

        from ehope.engine.checkpoint import (
            checkpoint_paths,
            load_training_state,
            save_weights,
            snapshot_stem,
        )

        save_weights(tmp / "last", torch.nn.Linear(2, 2), step=1)
        snap = snapshot_stem(tmp / "last", 1)
        for src, dst in zip(checkpoint_paths(tmp / "last")[:2], checkpoint_paths(snap)[:2]):
            shutil.copy(src, dst)
        checkpoint_paths(snap)[2].write_bytes(state_bytes(tmp))
        load_training_state(tmp / "last.safetensors")
    return run


def _pickle_exploit(tmp: Path) -> bytes:
    import pickle

    class Exploit:
        def __reduce__(self):
            return (os.system, (f"touch {tmp / 'pwned'}",))

    return pickle.dumps({"step": 1, "x": Exploit()})


def _legacy_pickle(tmp, base):
    import torch

    from ehope.engine.checkpoint import save_weights
    from ehope.engine.train_resume import restore

    save_weights(tmp / "last", torch.nn.Linear(2, 2), step=1)
    (tmp / "last.state.pt").write_bytes(_pickle_exploit(tmp))
    try:
        restore(tmp / "last.safetensors", None, None, None, None, None, mock.Mock(is_main=True))
    finally:
        assert not (tmp / "pwned").exists(), "the pickle ran"


def _state_with_header(body: dict, fmt: str = "ehope-training-state-1"):
    def make(tmp):
        from safetensors.torch import save

        return save({}, metadata={"format": fmt, "step": "1", "weights_sha256": "", "state": json.dumps(body)})
    return make


def _env(**env):
    def run(tmp, base):
        from ehope.engine.distributed import setup_distributed

        clean = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR",
                                                                   "MASTER_PORT")}
        with mock.patch.dict(os.environ, {**clean, **env}, clear=True):
            setup_distributed("cpu")
    return Case("env " + " ".join(f"{k}={v}" for k, v in env.items()), "env", run, "|".join(env))


def _cli(*argv, stdin_tmp: bool = False):
    """``ehope ARGV`` in-process ({tmp} and {root} are filled in); its exit code and stderr."""
    def run(tmp, base):
        from ehope.cli import main

        root = _copy(base, tmp) if any("{root}" in a for a in argv) else None
        args = [a.format(tmp=tmp, root=root) for a in argv]
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                rc = main(args)
            except SystemExit as exc:  # argparse
                rc = exc.code
        return CliResult(rc, err.getvalue())
    return run


def _subprocess(prepare, *argv):
    """The real ``python -m ehope ARGV`` in a subprocess (with the timeout), after ``prepare(root)``."""
    def run(tmp, base):
        root = _copy(base, tmp)
        prepare(root)
        args = [a.format(tmp=tmp, root=root) for a in argv]
        proc = subprocess.run([sys.executable, "-m", "ehope", *args], capture_output=True, text=True, check=False,
                              timeout=TIMEOUT_S * 3)
        return CliResult(proc.returncode, proc.stderr)
    return run


def _nan_detections(tmp, base):
    from ehope.commands.track import check_detections
    from ehope.structures import Boxes

    boxes = Boxes([[1.0, 2.0, 0.0], [np.nan, 0.0, 0.0]], [[2, 4, 1.5]] * 2, [0.0, 0.0], [0, 0], [[0, 0]] * 2, [0.9, 0.8])
    check_detections({"tok": boxes}, "dets.json")


def _unwritable_out(tmp, base):
    from ehope.cli import main

    root = _copy(base, tmp)
    real = os.access
    denied = tmp / "ro"
    denied.mkdir()
    with mock.patch("os.access", lambda p, mode, **kw: False if Path(p) == denied else real(p, mode, **kw)), \
            mock.patch("ehope.commands.detect.run_inference", side_effect=AssertionError("inference ran")):
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = main(["detect", str(root), "--version", VERSION, "--out", str(denied / "out")])
    return CliResult(rc, err.getvalue())


def _checkpoint_folder(tmp, base):
    from ehope.engine.inference import load_model

    (tmp / "run").mkdir()
    shutil.copy(SHIPPED.with_suffix(".safetensors"), tmp / "run" / "final.safetensors")
    load_model(tmp / "run")


def _sample_cycle(root):
    _edit(root, "sample", _cycle)


def _complex_npy_folder(root):
    (root / "frames").mkdir()
    np.save(root / "frames" / "a.npy", np.ones((10, 3), complex))


# ---------------------------------------------------------------------------- the cases

CASES = [
    # paths from a table
    Case("sample_data.filename ../", "paths", _first_sweep_to(lambda root, out: "../outside.pcd.bin"),
         r"sample_data.json: record 0 .*'filename'.*leads out of"),
    Case("sample_data.filename absolute", "paths", _first_sweep_to(lambda root, out: str(out)),
         r"sample_data.json: record 0 .*'filename'.*absolute path"),
    Case("sample_data.filename deep ../", "paths", _first_sweep_to(lambda root, out: "samples/../../outside.pcd.bin"),
         r"'filename'.*leads out of"),
    table_case("sample_data.filename integer", "sample_data", _set(0, "filename", 5), r"sample_data.json.*'filename'"),
    table_case("sample_data.filename null", "sample_data", _set(0, "filename", None), r"sample_data.json.*'filename'"),
    table_case("sample_data.filename NUL byte", "sample_data", _set(0, "filename", "samples/a\x00.pcd.bin"),
               r"sample_data.json.*'filename'"),
    # chains
    table_case("sample.next cycle", "sample", _cycle, r"sample.json: record \d+ .*'next' is on a cycle"),
    table_case("sample.next cycle (summary)", "sample", _cycle, r"sample.json: .*cycle", reader=_summary),
    table_case("sample.next self", "sample", _set(0, "next", "s0-0"), r"sample.json: record 0 .*'next' refers to the record itself"),
    table_case("sample.next bad link", "sample", _set(-1, "next", "s0-0"), r"sample.json: record \d+ .*'next'.*bad link"),
    table_case("sample_data.next cycle", "sample_data", _cycle, r"sample_data.json: .*cycle"),
    table_case("sample_data.prev self", "sample_data", _set(0, "prev", "sd0-0"), r"sample_data.json: record 0 .*'prev'.*itself"),
    table_case("sample_annotation.next self", "sample_annotation", _set(0, "next", "ann0-0-0"),
               r"sample_annotation.json: record 0 .*'next'.*itself"),
    table_case("sample_annotation.next dangling", "sample_annotation", _set(0, "next", "nope"),
               r"sample_annotation.json: record 0 .*'next' refers to sample_annotation 'nope'"),
    table_case("sample duplicate token", "sample", lambda r: r + [dict(r[0])], r"sample.json: record \d+ repeats token"),
    table_case("sample.json is {}", "sample", lambda r: {}, r"sample.json must be a JSON list of records, got dict"),
    table_case("sample.json list of strings", "sample", lambda r: ["a"], r"sample.json: record 0 is a str"),
    # poses and calibration
    table_case("ego_pose zero quaternion", "ego_pose", _set(0, "rotation", [0, 0, 0, 0]),
               r"ego_pose.json: record 0 .*'rotation' must be a unit quaternion"),
    table_case("ego_pose 1e300 translation", "ego_pose", _set(0, "translation", [1e300, 0, 0]),
               r"ego_pose.json: record 0 .*'translation'"),
    table_case("ego_pose 1e7 translation", "ego_pose", _set(3, "translation", [1e7, 0, 0]),
               r"ego_pose.json: record 3 .*'translation' is 1e\+07 m"),
    table_case("ego_pose NaN translation", "ego_pose", _set(0, "translation", [float("nan"), 0, 0]),
               r"ego_pose.json: record 0 .*'translation'"),
    table_case("calibrated_sensor zero rotation", "calibrated_sensor", _set(0, "rotation", [0, 0, 0, 0]),
               r"calibrated_sensor.json: record 0 .*unit quaternion"),
    table_case("calibrated_sensor 2x rotation", "calibrated_sensor", _set(0, "rotation", [2, 0, 0, 0]),
               r"calibrated_sensor.json: record 0 .*unit quaternion"),
    table_case("calibrated_sensor 1 km offset", "calibrated_sensor", _set(0, "translation", [1000, 0, 0]),
               r"calibrated_sensor.json: record 0 .*'translation'"),
    # types and values of records
    table_case("sample.timestamp null", "sample", _set(0, "timestamp", None), r"sample.json: record 0 .*'timestamp'"),
    table_case("sample.timestamp string", "sample", _set(0, "timestamp", "1532402927000000"),
               r"sample.json: record 0 .*'timestamp' must be an integer"),
    table_case("sample_data.timestamp float", "sample_data", _set(0, "timestamp", 1.5),
               r"sample_data.json: record 0 .*'timestamp'"),
    table_case("num_lidar_pts string", "sample_annotation", _set(0, "num_lidar_pts", "10"),
               r"sample_annotation.json: record 0 .*'num_lidar_pts'"),
    table_case("num_lidar_pts negative", "sample_annotation", _set(0, "num_lidar_pts", -3),
               r"sample_annotation.json: record 0 .*'num_lidar_pts'"),
    table_case("attribute token missing", "sample_annotation", _set(0, "attribute_tokens", ["nope"]),
               r"sample_annotation.json: record 0 .*'attribute_tokens' refers to attribute 'nope'"),
    table_case("attribute_tokens a string", "sample_annotation", _set(0, "attribute_tokens", "attr-x"),
               r"sample_annotation.json: record 0 .*'attribute_tokens'"),
    table_case("attribute_tokens holding a list", "sample_annotation", _set(0, "attribute_tokens", [[]]),
               r"sample_annotation.json: record 0 .*'attribute_tokens' refers to attribute \[\]"),
    table_case("annotation negative size", "sample_annotation", _set(0, "size", [-1.0, 4.0, 1.5]),
               r"sample_annotation.json: record 0 .*'size'"),
    table_case("annotation zero size", "sample_annotation", _set(0, "size", [0, 0, 0]), r"sample_annotation.json.*'size'"),
    table_case("annotation zero quaternion", "sample_annotation", _set(0, "rotation", [0, 0, 0, 0]),
               r"sample_annotation.json: record 0 .*unit quaternion"),
    table_case("annotation instance dangling", "sample_annotation", _set(0, "instance_token", "nope"),
               r"sample_annotation.json: record 0 .*'instance_token'"),
    table_case("token not a string", "sample", _set(0, "token", 7), r"sample.json: record 0 .*'token'"),
    # point files
    _npy_case("npy complex", lambda p: np.save(p, np.ones((5, 3), complex)), r"frame.npy: expected a real numeric.*complex"),
    _npy_case("npy object (pickle)", lambda p: np.save(p, np.array([[1, 2, 3]], object), allow_pickle=True),
              r"frame.npy: expected a real numeric.*object"),
    _npy_case("npy header 1e11 rows", lambda p: _npy_header(p, (10**11, 4)), r"frame.npy: 100,000,000,000 points, more than"),
    _npy_case("npy truncated", lambda p: _npy_header(p, (1000, 4), data=b"\0" * 64), r"frame.npy: .*truncated"),
    _npy_case("npy 7 columns", lambda p: np.save(p, np.ones((5, 7), np.float32)), r"frame.npy: expected .*\(5, 7\)"),
    _npy_case("npy 3-D", lambda p: np.save(p, np.ones((2, 5, 3), np.float32)), r"frame.npy: expected"),
    _npy_case("npy bool", lambda p: np.save(p, np.ones((5, 3), bool)), r"frame.npy: expected a real numeric.*bool"),
    _npy_case("npy structured", lambda p: np.save(p, np.zeros(5, [("x", "f4"), ("y", "f4"), ("z", "f4")])),
              r"frame.npy: expected"),
    _npy_case("npy text", lambda p: p.write_text("1 2 3\n"), r"frame.npy is not a NumPy .npy file"),
    _npy_case("npy empty file", lambda p: p.write_bytes(b""), r"frame.npy"),
    _pcd_case("pcd.bin 100 GiB sparse", 100 * 2**30, r"frame.pcd.bin holds 5,368,709,120 points, more than"),
    _pcd_case("pcd.bin 10 M points", 10_000_000 * 20, r"frame.pcd.bin holds 10,000,000 points, more than"),
    _pcd_case("pcd.bin odd size", 1001, r"frame.pcd.bin has 1001 bytes, not a multiple of 20"),
    Case("summary on a 100 GiB sparse sweep", "points", _summary_sparse, r"\.pcd\.bin holds .* points, more than"),
    # checkpoints
    Case("pickled last.state.pt", "checkpoint", _legacy_pickle, r"last.state.pt is a pickle .* not loaded"),
    Case("state file garbage", "checkpoint", _resumable_with(lambda tmp: b"garbage" * 3),
         r"last.step-00000001.state.safetensors is corrupt"),
    Case("state file a pickle", "checkpoint", _resumable_with(_pickle_exploit), r"state.safetensors is corrupt"),
    Case("state file other format", "checkpoint", _resumable_with(_state_with_header({}, fmt="x")),
         r"state.safetensors is corrupt: format 'x'"),
    Case("state file object ndarray", "checkpoint",
         _resumable_with(_state_with_header({"step": 1, "x": {"__ndarray__": ["object", [1], [0]]}})),
         r"state.safetensors is corrupt: bad __ndarray__"),
    Case("state file unknown tensor", "checkpoint",
         _resumable_with(_state_with_header({"step": 1, "x": {"__tensor__": "t9"}})), r"corrupt: bad __tensor__"),
    _checkpoint_case("checkpoint 1e9 channels", lambda c: c["backbone"].__setitem__("channels", [10**9] * 3),
                     r"backbone.channels\[0\]=1000000000 is more than"),
    _checkpoint_case("checkpoint 1e12 memory horizon", lambda c: c["memory"].__setitem__("horizon", 10**12),
                     r"memory.horizon=1000000000000 is more than"),
    _checkpoint_case("checkpoint string centres", lambda c: c["routing"]["router"].__setitem__("centers", "345"),
                     r"routing.router.centers: expected a list"),
    _checkpoint_case("checkpoint string channels", lambda c: c["head"].__setitem__("channels", "32"),
                     r"head.channels: expected an integer"),
    _checkpoint_case("checkpoint 1e6 x 1e6 grid", lambda c: c["pillars"].__setitem__("pillar_size", [1e-4, 1e-4]),
                     r"pillars.*(grid|pillar_size)"),
    Case("directory as --checkpoint", "checkpoint", _checkpoint_folder, r"run is a folder.*final.safetensors"),
    # environment and options
    _env(WORLD_SIZE="two"),
    _env(WORLD_SIZE="2", RANK="5"),
    _env(RANK="-1"),
    _env(WORLD_SIZE="100000000"),
    _env(WORLD_SIZE="2", RANK="0"),  # no MASTER_ADDR: would fail (or wait) inside torch
    Case("detect --threads 100000", "options", _cli("detect", "{tmp}", "--out", "{tmp}/o", "--threads", "100000"),
         r"--threads: .*at most 1024"),
    Case("track --seed 1e20", "options", _cli("track", "{tmp}", "--seed", "1e20"), r"--seed: .*not an integer"),
    Case("track --seed 2**70", "options", _cli("track", "{tmp}", "--seed", str(2**70)), r"--seed: .*at most"),
    Case("train --seed 2**40", "options", _cli("train", "--dataroot", "{tmp}", "--out", "{tmp}/o", "--seed", str(2**40)),
         r"--seed .*at most"),
    Case("detect unwritable --out", "options", _unwritable_out, r"--out .*cannot be written"),
    Case("track --detections NaN translation", "options", _nan_detections, r"dets.json: sample tok: box 1 .*translation"),
    # the real CLI, in a subprocess
    Case("cli: summary on a sample.next cycle", "cli", _subprocess(_sample_cycle, "summary", "{root}", "--version", VERSION),
         r"sample.json: .*cycle"),
    Case("cli: detect on a complex .npy", "cli", _subprocess(_complex_npy_folder, "detect", "{root}/frames", "--out",
                                                            "{tmp}/det", "--no-progress"), r"a.npy: expected a real numeric"),
]


# ---------------------------------------------------------------------------- verdicts


class _Hang(BaseException):
    pass


@contextlib.contextmanager
def _time_limit(seconds: float):
    def on_alarm(*_):
        raise _Hang
    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def verdict(case: Case, tmp: Path, base: Path) -> tuple[bool, str]:
    """(OK, why) for one case: OK is a one-line ehope error (or exit code 2) that names ``case.match``."""
    try:
        with _time_limit(TIMEOUT_S):
            result = case.run(tmp, base)
    except _Hang:
        return False, f"hang (still running after {TIMEOUT_S} s)"
    except subprocess.TimeoutExpired:
        return False, "hang (the subprocess ran past its timeout)"
    except (EhopeError, OutputExistsError) as err:
        message = str(err)
    except Exception as err:  # noqa: BLE001 - any other exception is the finding
        return False, f"traceback: {type(err).__name__}: {err}"[:300]
    else:
        if not isinstance(result, CliResult):
            return False, "silent: accepted without an error"
        lines = [ln for ln in result.stderr.splitlines() if ln.strip() and not ln.startswith("usage:")
                 and not ln.startswith("  ")]
        if result.rc != 2 or "Traceback" in result.stderr or len(lines) != 1:
            return False, f"exit code {result.rc}, stderr {result.stderr.strip()[-300:]!r}"
        message = lines[0]
    if "\n" in message:
        return False, f"a message of several lines: {message[:200]!r}"
    if not re.search(case.match, message):
        return False, f"unclear: {message[:300]!r} does not name {case.match!r}"
    return True, message


RESULTS: dict[str, tuple[bool, str]] = {}


@pytest.fixture(scope="module")
def base_root(tmp_path_factory):
    from conftest import write_mini_layout

    return write_mini_layout(tmp_path_factory.mktemp("fuzz_base"), scenes=("scene-0061",), keys=2)


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_gets_a_one_line_error(case, tmp_path, base_root):
    ok, why = verdict(case, tmp_path, base_root)
    RESULTS[case.name] = (ok, why)
    assert ok, f"{case.area}: {case.name}: {why}"


def summary_line(results: dict[str, tuple[bool, str]]) -> str:
    bad = [f"{name} ({why})" for name, (ok, why) in results.items() if not ok]
    return f"fuzz: {len(results)} cases, {len(results) - len(bad)} OK, {len(bad)} not OK" + \
        ("".join(f"\n  not OK: {b}" for b in bad))


def test_zz_summary(capsys):
    """The one-line summary of the cases run above (all of them, in a full run of this file)."""
    with capsys.disabled():
        print("\n" + summary_line(RESULTS))
    assert all(ok for ok, _ in RESULTS.values())


# ---------------------------------------------------------------------------- random inputs


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=400), suffix=st.sampled_from([".npy", ".pcd.bin"]), header=st.booleans())
def test_random_point_files_are_read_or_refused(tmp_path, data, suffix, header):
    from ehope.data.frames import read_frame_file
    from ehope.errors import DataError

    path = tmp_path / f"x{suffix}"
    path.write_bytes((b"\x93NUMPY\x01\x00" if header and suffix == ".npy" else b"") + data)
    try:
        pts = read_frame_file(path)
    except DataError as err:
        assert "\n" not in str(err) and path.name in str(err)
    else:
        assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 5 and np.isfinite(pts).all()


_JSON = st.recursive(st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats() | st.text(max_size=5),
                     lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=4),
                     max_leaves=12)
_FIELDS = {"sample": ("timestamp", "next", "prev", "scene_token"), "sample_data": ("filename", "timestamp", "next", "prev",
           "ego_pose_token"), "ego_pose": ("translation", "rotation"), "calibrated_sensor": ("translation", "rotation"),
           "sample_annotation": ("translation", "size", "rotation", "num_lidar_pts", "attribute_tokens", "next")}


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(table=st.sampled_from(sorted(_FIELDS)), pick=st.integers(0, 10), index=st.integers(0, 3), value=_JSON)
def test_random_table_values_are_loaded_or_named(base_root, table, pick, index, value):
    from ehope.errors import DataError

    field = _FIELDS[table][pick % len(_FIELDS[table])]
    with tempfile.TemporaryDirectory() as tmp:
        root = _copy(base_root, Path(tmp))
        _edit(root, table, lambda r: (r[index % len(r)].__setitem__(field, value), r)[1])
        try:
            with _time_limit(TIMEOUT_S):
                _read_all(root)
        except DataError as err:
            assert "\n" not in str(err)
            assert f"{table}.json" in str(err) or "LiDAR file" in str(err) or "sample" in str(err)


@settings(max_examples=40, deadline=None)
@given(body=_JSON)
def test_random_training_state_json_is_decoded_or_refused(body):
    from ehope.engine.checkpoint import _decode
    from ehope.errors import CheckpointError

    try:
        _decode(body, {}, Path("s.state.safetensors"))
    except CheckpointError as err:
        assert "s.state.safetensors is corrupt" in str(err)


# ---------------------------------------------------------------------------- as a script

def main() -> int:
    sys.path.insert(0, str(Path(__file__).parent))
    from conftest import write_mini_layout

    with tempfile.TemporaryDirectory() as tmp:
        base = write_mini_layout(Path(tmp) / "base", scenes=("scene-0061",), keys=2)
        results = {}
        for i, case in enumerate(CASES):
            case_tmp = Path(tmp) / f"case{i}"
            case_tmp.mkdir()
            results[case.name] = verdict(case, case_tmp, base)
            ok, why = results[case.name]
            print(f"{'OK    ' if ok else 'NOT OK'} {case.area:10s} {case.name}: {why}")
    print(summary_line(results))
    return 0 if all(ok for ok, _ in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
