"""Issue 14 through the real CLI: one-line errors (exit 2) instead of tracebacks, locked trace outputs,
--on-error skip, tampered fixtures, scene files that used to crash, pool workers that die with the parent.

Each case ran into a raw traceback, a corrupt file, or a leftover process before issue 14.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from models.config import tiny
from runtime.bundle import BundleError
from runtime.fake_bundle import write_fake_bundle, write_fake_fixtures

ROOT = Path(__file__).resolve().parents[1]
FIXTURE_SCENES = ROOT / "scenes" / "fixtures"


def awam(*args, timeout=300, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "awam", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout)


def one_line_refusal(proc, *fragments) -> None:
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-1000:], proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    for fragment in fragments:
        assert fragment in proc.stderr, proc.stderr[-2000:]


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    """An unsigned fake bundle with fixtures (verify needs them)."""
    root = str(tmp_path_factory.mktemp("fake") / "bundle")
    write_fake_bundle(root, tiny().to_dict(), seed=0)
    write_fake_fixtures(root)
    return root


@pytest.fixture
def fake_copy(fake, tmp_path):
    root = str(tmp_path / "bundle")
    shutil.copytree(fake, root)
    return root


# -- the top-level handler -------------------------------------------------------------------------------

def test_unexpected_exception_is_one_line_exit_2_and_debug_shows_traceback(tmp_path):
    (tmp_path / "boom_cmd.py").write_text("def configure(p):\n    pass\n\n"
                                          "def run(args):\n    raise KeyError('deep inside')\n")
    script = ("import sys; sys.path.insert(0, sys.argv[1]); import awam.cli as c; "
              "c.COMMANDS['boom'] = ('boom_cmd', 'raises'); raise SystemExit(c.main(sys.argv[2:]))")
    plain = subprocess.run([sys.executable, "-c", script, str(tmp_path), "boom"], cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
    one_line_refusal(plain, "awam boom: error: KeyError", "--debug")
    assert len(plain.stderr.strip().splitlines()) == 1
    debug = subprocess.run([sys.executable, "-c", script, str(tmp_path), "--debug", "boom"], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
    assert debug.returncode != 0 and "Traceback" in debug.stderr and "deep inside" in debug.stderr


def _png_header_only(path: Path, width: int, height: int) -> None:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 16)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def test_png_header_claiming_60000x60000_is_a_named_error(fake, tmp_path):
    image = tmp_path / "huge.png"
    _png_header_only(image, 60000, 60000)
    proc = awam("plan", fake, "--allow-unsigned", "--image", image, "--speed", 5, "--command", "straight")
    one_line_refusal(proc, "huge.png", "not a readable image")


# -- tampered fixtures in awam verify -------------------------------------------------------------------------

def _index(root) -> dict:
    return json.load(open(os.path.join(root, "fixtures", "index.json")))


def _write_index(root, index) -> None:
    json.dump(index, open(os.path.join(root, "fixtures", "index.json"), "w"))


def _pickled(root):
    rel = _index(root)["graphs"]["head_5"]
    data = dict(np.load(os.path.join(root, rel)))
    data["in/history"] = np.array([object()] * 12, dtype=object).reshape(1, 12)
    np.savez(os.path.join(root, rel), **data)


def _dotdot(root):
    index = _index(root)
    index["graphs"]["head_5"] = "fixtures/../../outside.npz"
    _write_index(root, index)


def _truncated(root):
    path = os.path.join(root, _index(root)["plans"][0]["file"])
    raw = open(path, "rb").read()
    open(path, "wb").write(raw[: len(raw) // 2])


def _wrong_dtype(root):
    rel = _index(root)["graphs"]["head_5"]
    data = dict(np.load(os.path.join(root, rel)))
    data["in/history"] = data["in/history"].astype(np.float64)
    np.savez(os.path.join(root, rel), **data)


def _bad_mode(root):
    index = _index(root)
    index["plans"][0]["mode"] = "teleport"
    _write_index(root, index)


def _float_exit(root):
    index = _index(root)
    fixed = next(p for p in index["plans"] if p["mode"] == "fixed")
    fixed["exit"] = float(fixed["exit"])
    _write_index(root, index)


def _string_eta(root):
    index = _index(root)
    index["plans"][0]["eta"] = "90"
    _write_index(root, index)


def _bad_image(root):
    rel = _index(root)["plans"][0]["file"]
    data = dict(np.load(os.path.join(root, rel)))
    data["image"] = data["image"].astype(np.float32)
    np.savez(os.path.join(root, rel), **data)


TAMPERED = {"pickled_object_array": (_pickled, "without pickles"), "dotdot_path": (_dotdot, ".."),
            "truncated_npz": (_truncated, "not a readable .npz"), "wrong_dtype": (_wrong_dtype, "dtype float64"),
            "unknown_mode": (_bad_mode, "mode"), "float_exit": (_float_exit, "exit"),
            "string_eta": (_string_eta, "eta"), "float_image": (_bad_image, "image")}


@pytest.mark.parametrize("case", sorted(TAMPERED))
def test_tampered_fixture_refused_naming_the_file(fake_copy, case):
    from runtime.fixtures_check import check_bundle_fixtures

    tamper, fragment = TAMPERED[case]
    tamper(fake_copy)
    with pytest.raises(BundleError) as info:
        check_bundle_fixtures(fake_copy, trust={"allow_unsigned": True})
    assert fragment in str(info.value) and "fixtures" in str(info.value), str(info.value)


def test_tampered_fixture_through_awam_verify_is_one_line(fake_copy):
    _pickled(fake_copy)
    one_line_refusal(awam("verify", fake_copy, "--allow-unsigned"), "refused", "without pickles")


# -- scene files --------------------------------------------------------------------------------------------

def _scene_without_lanes(src: Path, dst: Path) -> None:
    from scenes.io import META_FIELD

    data = dict(np.load(src))
    for key in ("lane_points",):
        data[key] = np.zeros((0, 2), np.float32)
    for key in ("lane_heading_rad", "lane_half_width_m", "lane_s_m"):
        data[key] = np.zeros((0,), np.float32)
    data["lane_strip"] = np.zeros((0,), np.int32)
    assert META_FIELD in data
    np.savez_compressed(dst, **data)


def _scene_with_deep_meta(src: Path, dst: Path, depth: int) -> None:
    from scenes.io import META_FIELD

    data = dict(np.load(src))
    meta = json.loads(data[META_FIELD].tobytes())
    text = json.dumps(meta)[:-1] + ', "x": ' + "[" * depth + "]" * depth + "}"
    data[META_FIELD] = np.frombuffer(text.encode(), dtype=np.uint8)
    np.savez_compressed(dst, **data)


@pytest.mark.parametrize("depth", [100000, 500])
def test_scene_metadata_nested_deep_is_a_scene_file_error(tmp_path, depth):
    from scenes.io import SceneFileError, load_scene

    src = sorted(FIXTURE_SCENES.glob("*.npz"))[0]
    _scene_with_deep_meta(src, tmp_path / "deep.npz", depth)
    with pytest.raises(SceneFileError, match="nested"):
        load_scene(tmp_path / "deep.npz")


def test_scene_without_lanes_is_a_scene_file_error(tmp_path):
    from scenes.io import SceneFileError, load_scene

    _scene_without_lanes(sorted(FIXTURE_SCENES.glob("*.npz"))[0], tmp_path / "nolanes.npz")
    with pytest.raises(SceneFileError, match="lane"):
        load_scene(tmp_path / "nolanes.npz")


@pytest.fixture
def mixed_scenes(tmp_path):
    """Three good fixture scenes, one without lanes, one truncated file."""
    d = tmp_path / "scenes"
    d.mkdir()
    good = sorted(FIXTURE_SCENES.glob("*.npz"))[:3]
    for path in good:
        shutil.copy(path, d / path.name)
    _scene_without_lanes(good[0], d / "zz-nolanes.npz")
    raw = good[1].read_bytes()
    (d / "zz-truncated.npz").write_bytes(raw[: len(raw) // 3])
    return d


def test_trace_stops_at_a_bad_scene_naming_its_file(fake, mixed_scenes, tmp_path):
    proc = awam("trace", fake, "--allow-unsigned", "--scenes", mixed_scenes, "--out", tmp_path / "t.jsonl",
                "--threads", 1, "--no-evaluate")
    one_line_refusal(proc, "zz-")


def test_trace_on_error_skip_reports_and_traces_the_rest(fake, mixed_scenes, tmp_path):
    out = tmp_path / "t.jsonl"
    proc = awam("trace", fake, "--allow-unsigned", "--scenes", mixed_scenes, "--out", out, "--threads", 1,
                "--no-evaluate", "--on-error", "skip")
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "SKIPPED 2" in proc.stderr and "Traceback" not in proc.stderr
    skipped = [json.loads(line) for line in open(f"{out}.skipped.jsonl")]
    assert sorted(Path(s["file"]).name for s in skipped) == ["zz-nolanes.npz", "zz-truncated.npz"]
    assert all(s["reason"] for s in skipped)
    assert len(open(out).read().splitlines()) == 1 + 3  # header + the three good scenes


def test_scenes_score_on_error_skip(mixed_scenes):
    proc = awam("scenes", "score", mixed_scenes, "--json", "--on-error", "skip")
    assert proc.returncode == 1, proc.stderr[-2000:]
    result = json.loads(proc.stdout)
    assert result["scenes"] == 3 and len(result["skipped"]) == 2
    assert Path(f"{mixed_scenes}.skipped.jsonl").is_file()
    one_line_refusal(awam("scenes", "score", mixed_scenes, "--json"), "zz-")


# -- trace output locking --------------------------------------------------------------------------------------

def test_second_writer_of_a_trace_file_is_refused(fake, tmp_path):
    from calibration.output_lock import OutputLock

    out = tmp_path / "t.jsonl"
    held = OutputLock(out)  # as a first `awam trace` run holds it
    try:
        proc = awam("trace", fake, "--allow-unsigned", "--scenes", FIXTURE_SCENES, "--out", out, "--threads", 1,
                    "--no-evaluate", "--limit", 1)
        one_line_refusal(proc, "another writer")
        assert not out.exists()  # refused before the file was created or truncated
    finally:
        held.release()
    proc = awam("trace", fake, "--allow-unsigned", "--scenes", FIXTURE_SCENES, "--out", out, "--threads", 1,
                "--no-evaluate", "--limit", 1)
    assert proc.returncode == 0, proc.stderr[-2000:]


# -- scene generation workers ------------------------------------------------------------------------------

def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        out += [int(t) for t in text]
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


@pytest.mark.slow
def test_generate_workers_die_with_their_parent(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "awam", "scenes", "generate", "--out", str(tmp_path / "s"),
                             "--n", "200", "--split", "train", "--workers", "2"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        workers = []
        while time.monotonic() < deadline and len(workers) < 2:
            time.sleep(0.2)
            workers = _children(proc.pid)
        assert len(workers) >= 2, "the pool never started"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(_alive(w) for w in workers):
            time.sleep(0.2)
        assert not any(_alive(w) for w in workers), "pool workers outlived their parent"
    finally:
        for w in _children(proc.pid) if _alive(proc.pid) else []:
            os.kill(w, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()


def test_bench_soak_reports_rss_growth_and_identical_repeats(fake):
    proc = awam("bench", fake, "--allow-unsigned", "--soak", 4, "--threads", 1)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "growth" in proc.stdout and "MB" in proc.stdout and "4 repeated plans of one frame: 0 differ" in proc.stdout


def test_memory_limit_option_refuses_a_bundle_over_it(fake, tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "f.png"), np.zeros((90, 160, 3), np.uint8))
    proc = awam("plan", fake, "--allow-unsigned", "--memory-limit-mb", 0.05, "--image", tmp_path / "f.png",
                "--speed", 5, "--command", "straight")
    one_line_refusal(proc, "memory limit")
