"""Runtime.plan on real onnxruntime sessions of a fake bundle: Algorithm 1, modes, determinism, deadline,
text table, external data, fixture replay; and on a real tiny export when export is importable."""
from __future__ import annotations

import json
import math
import os
import shutil

import numpy as np
import pytest

from models.config import tiny
from runtime.bundle import load_bundle
from runtime.fake_bundle import write_fake_bundle, write_fake_fixtures, write_manifest
from runtime.fixtures_check import check_bundle_fixtures
from runtime.noise import draw_plan_noise
from runtime.planner import Runtime, command_one_hot


def algorithm1(qs, eta):
    """The contract's rule, written independently: (stop index, best index)."""
    best = None
    for i, q in enumerate(qs):
        if best is None or q > qs[best]:
            best = i
        if qs[best] >= eta or i == len(qs) - 1:
            return i, best


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("fake") / "bundle")
    write_fake_bundle(root, tiny().to_dict(), seed=3, external_data=("segment_5_9",))
    write_fake_fixtures(root, seed=0)
    return root


@pytest.fixture(scope="module")
def runtime(bundle_dir):
    return Runtime(load_bundle(bundle_dir, allow_unsigned=True), intra_op_threads=1)


@pytest.fixture(scope="module")
def frame():
    rng = np.random.default_rng(7)
    image = rng.integers(0, 256, (120, 200, 3), dtype=np.uint8)
    history = np.zeros((4, 7), dtype=np.float32)
    history[:, 0], history[:, 3] = [-6.0, -4.0, -2.0, 0.0], 4.0
    return image, history, command_one_hot("left")


def test_trace_runs_every_exit_once_and_picks_the_best(runtime, frame):
    result = runtime.plan(*frame, seed=1, mode="trace")
    exits = list(runtime.bundle.exits)
    assert [a.exit for a in result.attempts] == exits
    qs = [a.q for a in result.attempts]
    _, best = algorithm1(qs, math.inf)
    assert result.selected_exit == exits[best] and result.exit_block == exits[-1]
    np.testing.assert_array_equal(result.trajectory, result.attempts[best].trajectory)
    assert [k for k in result.timings_ms if k.startswith("segment@")] == [f"segment@{b}" for b in exits]
    for a in result.attempts:
        assert a.trajectory.shape == (8, 3) and a.trajectory.dtype == np.float32
        assert a.components.shape == (6,)
        assert a.q == pytest.approx(runtime.gamma.q(a.components))


def test_adaptive_matches_algorithm1_on_trace_q_for_every_threshold(runtime, frame):
    trace = runtime.plan(*frame, seed=2, mode="trace")
    qs = [a.q for a in trace.attempts]
    exits = list(runtime.bundle.exits)
    etas = sorted({0.0, 101.0, *qs, *[q + 1e-3 for q in qs]})
    stops = set()
    for eta in etas:
        result = runtime.plan(*frame, seed=2, mode="adaptive", eta=eta)
        stop, best = algorithm1(qs, eta)
        stops.add(stop)
        assert (result.exit_block, result.selected_exit) == (exits[stop], exits[best]), eta
        assert [a.q for a in result.attempts] == qs[:stop + 1]  # the same values as the trace, bit for bit
        segments = [k for k in result.timings_ms if k.startswith("segment@")]
        assert segments == [f"segment@{b}" for b in exits[:stop + 1]]  # nothing beyond the stop exit
    assert len(stops) > 1  # the thresholds exercised more than one stopping point


def test_fixed_runs_only_up_to_its_exit_and_matches_trace(runtime, frame):
    trace = runtime.plan(*frame, seed=4, mode="trace")
    for attempt in trace.attempts:
        result = runtime.plan(*frame, seed=4, mode="fixed", exit=attempt.exit)
        assert [a.exit for a in result.attempts] == [attempt.exit]
        assert [k for k in result.timings_ms if k.startswith("head@")] == [f"head@{attempt.exit}"]
        np.testing.assert_array_equal(result.trajectory, attempt.trajectory)
    full = runtime.plan(*frame, seed=4, mode="full")
    np.testing.assert_array_equal(full.trajectory, trace.attempts[-1].trajectory)


def test_bad_arguments(runtime, frame):
    with pytest.raises(ValueError, match="fixed mode needs exit"):
        runtime.plan(*frame, mode="fixed", exit=7)
    with pytest.raises(ValueError, match="only for mode 'fixed'"):
        runtime.plan(*frame, mode="trace", exit=5)
    with pytest.raises(ValueError, match="mode must be one of"):
        runtime.plan(*frame, mode="fast")
    with pytest.raises(ValueError, match="uint8 H x W x 3"):
        runtime.plan(frame[0].astype(np.float32), *frame[1:])
    with pytest.raises(ValueError, match="ego_history must be"):
        runtime.plan(frame[0], frame[1][:3], frame[2])
    with pytest.raises(ValueError, match="noise 'video_noise'"):
        noise = draw_plan_noise(runtime.config, 0)
        noise["video_noise"] = noise["video_noise"][:1]
        runtime.plan(*frame, noise=noise)


def test_deterministic_bit_identical_across_runtimes(bundle_dir, runtime, frame):
    other = Runtime(load_bundle(bundle_dir, allow_unsigned=True), intra_op_threads=1)
    a = runtime.plan(*frame, seed=11, mode="trace")
    b = other.plan(*frame, seed=11, mode="trace")
    c = runtime.plan(*frame, seed=11, mode="trace")
    for x, y in ((a, b), (a, c)):
        for p, q in zip(x.attempts, y.attempts):
            assert p.trajectory.tobytes() == q.trajectory.tobytes()
            assert p.components.tobytes() == q.components.tobytes() and p.q == q.q
    d = runtime.plan(*frame, seed=12, mode="trace")
    assert d.attempts[0].trajectory.tobytes() != a.attempts[0].trajectory.tobytes()


def test_explicit_noise_equals_seeded_noise(runtime, frame):
    a = runtime.plan(*frame, seed=5, mode="trace")
    b = runtime.plan(*frame, noise=draw_plan_noise(runtime.config, 5), mode="trace")
    assert [x.trajectory.tobytes() for x in a.attempts] == [x.trajectory.tobytes() for x in b.attempts]


def test_frame_inputs_are_filled_in_place_in_the_bound_buffers_with_the_contract_values(runtime, frame):
    from runtime.preprocess import preprocess

    result = runtime.plan(*frame, seed=9, mode="full")
    store = runtime.runner.store
    noise = draw_plan_noise(runtime.config, 9)
    b = runtime.bundle.exits[-1]
    want = dict(zip(("backbone_image", "scorer_image"), preprocess(frame[0], runtime.preprocessing)))
    want |= {"video_noise": noise["video_noise"], f"noise_init@{b}": noise[f"head_noise_init/{b}"][None],
             f"noise_steps@{b}": noise[f"head_noise_steps/{b}"][None]}
    for key, value in want.items():
        assert store.host(key).ctypes.data == store.value(key).data_ptr(), key  # the CPU buffer itself: no copy
        assert store.read(key).tobytes() == value.tobytes(), key
    assert result.exit_block == b


def test_text_context_is_the_captions_table_row(bundle_dir, frame):
    from runtime.bundle import BundleError

    rt = Runtime(load_bundle(bundle_dir, allow_unsigned=True), intra_op_threads=1)
    image, history, command = frame
    first = rt.plan(image, history, command, seed=0, mode="full")
    again = rt.plan(image, history, command, seed=0, mode="full")
    written = rt.runner.store.read("text_context")[0]
    row = rt.bundle.text.lookup(first.caption)
    np.testing.assert_array_equal(written[:row.shape[0]], row)
    assert np.all(written[row.shape[0]:] == 0)  # zero-padded to the prologue's rows
    fast = history.copy()
    fast[:, 3] = 12.0
    other = rt.plan(image, fast, command, seed=0, mode="full")
    assert first.caption == again.caption != other.caption
    np.testing.assert_array_equal(first.trajectory, again.trajectory)
    assert first.trajectory.tobytes() != other.trajectory.tobytes()  # the text context reaches the plan
    rt.config["caption_speed_bands_mps"] = [0.5, 3.0, 4.0]  # a caption builder out of step with the table
    with pytest.raises(BundleError, match=r"text/contexts.npy: caption 'Vehicle fast at "):
        rt.plan(image, history, command, seed=0, mode="full")


def test_deadline_stops_before_an_exit_predicted_to_overrun(bundle_dir, tmp_path, frame):
    root = str(tmp_path / "bundle")
    shutil.copytree(bundle_dir, root)
    with open(os.path.join(root, "manifest.json")) as handle:
        data = json.load(handle)
    exits = data["exits"]
    stages = {f"{s}@{b}": 0.0 for b in exits for s in ("segment", "head", "scorer_traj")}
    stages[f"segment@{exits[2]}"] = 1e6  # the third exit can never fit
    data["latency_profile"] = {"stages_ms": stages}
    write_manifest(root, data)
    rt = Runtime(load_bundle(root, allow_unsigned=True), intra_op_threads=1)
    result = rt.plan(*frame, seed=0, mode="trace", deadline_ms=1e5)
    assert result.deadline_hit and [a.exit for a in result.attempts] == exits[:2]
    assert result.selected_exit in exits[:2]
    relaxed = rt.plan(*frame, seed=0, mode="trace", deadline_ms=1e7)
    assert not relaxed.deadline_hit and len(relaxed.attempts) == len(exits)


def test_fixture_replay_passes_and_catches_a_changed_reference(bundle_dir, tmp_path):
    report = check_bundle_fixtures(bundle_dir, trust={"allow_unsigned": True})
    assert report["ok"], report
    assert {r["graph"] for r in report["graphs"]} == set(load_bundle(bundle_dir, allow_unsigned=True).graphs)
    assert {r["mode"] for r in report["plans"]} == {"adaptive", "fixed", "full", "trace"}
    root = str(tmp_path / "bundle")
    shutil.copytree(bundle_dir, root)
    path = os.path.join(root, "fixtures", "graph_head_9.npz")
    data = dict(np.load(path, allow_pickle=False))
    data["out/trajectory"] = data["out/trajectory"] + np.float32(1e-3)
    np.savez(path, **data)
    bad = check_bundle_fixtures(root, trust={"allow_unsigned": True})
    row = next(r for r in bad["graphs"] if r["graph"] == "head_9")
    assert not bad["ok"] and not row["ok"] and row["max_abs"] == pytest.approx(1e-3, rel=1e-2)


def test_real_tiny_export_plans_in_every_mode(tiny_bundle, frame):
    rt = Runtime(load_bundle(tiny_bundle, allow_unsigned=True), intra_op_threads=2)  # the session's shared tiny export
    trace = rt.plan(*frame, seed=0, mode="trace")
    assert [a.exit for a in trace.attempts] == list(rt.bundle.exits)
    assert all(np.all(np.isfinite(a.trajectory)) for a in trace.attempts)
    for mode, kwargs in (("adaptive", {}), ("full", {}), ("fixed", {"exit": rt.bundle.exits[1]})):
        result = rt.plan(*frame, seed=0, mode=mode, **kwargs)
        ref = next(a for a in trace.attempts if a.exit == result.selected_exit)
        np.testing.assert_array_equal(result.trajectory, ref.trajectory)
