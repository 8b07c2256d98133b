"""The runtime, `awam plan`, `awam calibrate` and `awam verify BUNDLE` (no checkpoint) work where importing torch fails.

Each check runs in a fresh interpreter whose sys.meta_path refuses torch (ImportError), on a real fake
bundle on disk; the runtime must also not pull in models or export.
"""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest

from models.config import tiny
from runtime.fake_bundle import write_fake_bundle, write_fake_fixtures

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BLOCK_TORCH = textwrap.dedent("""
    import sys
    class _BlockTorch:
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ImportError(f"torch is blocked in this test ({name})")
            return None
    sys.meta_path.insert(0, _BlockTorch())
    try:
        import torch  # noqa: F401
        raise SystemExit("the torch blocker does not work")
    except ImportError:
        pass
""")


def run_blocked(code: str, timeout: int = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCK_TORCH + textwrap.dedent(code)], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def bundle_and_image(tmp_path_factory):
    base = tmp_path_factory.mktemp("torchfree")
    root = str(base / "bundle")
    write_fake_bundle(root, tiny().to_dict(), seed=1, external_data=("head_30",))
    write_fake_fixtures(root, seed=0)
    image = str(base / "frame.png")
    cv2.imwrite(image, np.random.default_rng(0).integers(0, 256, (96, 160, 3), dtype=np.uint8))
    return root, image


def test_runtime_load_and_plan_without_torch(bundle_and_image):
    root, _ = bundle_and_image
    proc = run_blocked(f"""
        import numpy as np
        from runtime.bundle import load_bundle
        from runtime.planner import Runtime, command_one_hot
        from runtime.fixtures_check import check_bundle_fixtures
        rt = Runtime(load_bundle({root!r}, allow_unsigned=True))
        history = np.zeros((4, 7), np.float32)
        for mode, kw in (("adaptive", {{}}), ("fixed", {{"exit": 9}}), ("full", {{}}), ("trace", {{}})):
            r = rt.plan(np.zeros((64, 64, 3), np.uint8), history, command_one_hot("right"), seed=0, mode=mode, **kw)
            assert r.trajectory.shape == (8, 3)
        assert check_bundle_fixtures({root!r}, trust={{"allow_unsigned": True}})["ok"]
        leaked = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "models", "export"))
        assert not leaked, leaked
        print("TORCH-FREE OK")
    """)
    assert proc.returncode == 0 and "TORCH-FREE OK" in proc.stdout, proc.stderr[-3000:]


def test_awam_plan_cli_without_torch(bundle_and_image):
    root, image = bundle_and_image
    proc = run_blocked(f"""
        from awam.cli import main
        raise SystemExit(main(["plan", {root!r}, "--allow-unsigned", "--image", {image!r}, "--speed", "5", "--command", "straight",
                               "--threads", "1"]))
    """)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "stopped at exit" in proc.stdout and "segment@5" in proc.stdout and "scorer_traj@" in proc.stdout
    proc = run_blocked(f"""
        import json, io, contextlib
        from awam.cli import main
        buffer = io.StringIO()
        with contextlib.redirect_stdout(buffer):
            rc = main(["plan", {root!r}, "--allow-unsigned", "--image", {image!r}, "--speed", "5", "--command", "left", "--json",
                       "--mode", "trace"])
        out = json.loads(buffer.getvalue())
        assert rc == 0 and len(out["attempts"]) == 6 and len(out["trajectory"]) == 8, out
        print("JSON OK")
    """)
    assert proc.returncode == 0 and "JSON OK" in proc.stdout, proc.stderr[-3000:]


def test_awam_plan_cli_clear_errors(bundle_and_image, tmp_path):
    root, image = bundle_and_image
    not_image = tmp_path / "notes.png"
    not_image.write_text("not a png")
    for argv, message in (([root, "--image", str(tmp_path / "missing.png")], "image file does not exist"),
                          ([root, "--image", str(not_image)], "not a readable image"),
                          ([str(tmp_path), "--image", image], "bad bundle")):
        proc = run_blocked(f"""
            from awam.cli import main
            raise SystemExit(main(["plan", *{argv!r}, "--speed", "5", "--command", "straight", "--allow-unsigned"]))
        """)
        assert proc.returncode == 2 and message in proc.stderr, (argv, proc.stderr[-2000:])


def test_awam_verify_without_checkpoint_without_torch(bundle_and_image):
    if importlib.util.find_spec("export.verify_cli") is None:
        pytest.skip("export/verify_cli.py is not there yet (the export engineer writes it in parallel)")
    root, _ = bundle_and_image
    proc = run_blocked(f"""
        from awam.cli import main
        raise SystemExit(main(["verify", {root!r}, "--allow-unsigned"]))
    """, timeout=300)
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-3000:])


def test_awam_calibrate_and_its_scorer_report_without_torch(bundle_and_image, tmp_path):
    """`awam calibrate` (the runtime-only install runs it) selects eta and prints the scorer report
    (calibration.scorer_quality) with torch import-blocked, and loads no models / export module."""
    from calibration.synthetic import write_synthetic_trace

    root, _ = bundle_and_image
    rng = np.random.default_rng(0)
    q = np.sort(rng.uniform(40, 100, size=(40, 6)), axis=1)
    true = np.clip(q / 100 + rng.normal(0, 0.05, size=(40, 6)), 0, 1)
    trace = str(tmp_path / "t.jsonl")
    write_synthetic_trace(trace, q, true, exit_ms=[[3.0, 1.0, 0.5]] * 6)
    proc = run_blocked(f"""
        import sys
        from awam.cli import main
        rc = main(["calibrate", {root!r}, "--traces", {trace!r}, "--budget-ms", "20", "--dry-run", "--allow-unsigned"])
        leaked = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "models", "export"))
        assert not leaked, leaked
        raise SystemExit(rc)
    """)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "scorer over 40 scenes: its pick among the exits" in proc.stdout and "chosen eta" in proc.stdout
