"""`awam demo`, the README Quickstart's main job, from the committed model and fixture scenes."""
from __future__ import annotations

import json
import subprocess
import sys

from tests.conftest import ROOT


def test_demo_runs_end_to_end_and_every_plan_equals_the_replay(tmp_path):
    out = tmp_path / "demo"
    n_calibration = 12  # the default is 300 generated scenes; a few keep the suite fast on the same path
    proc = subprocess.run([sys.executable, "-m", "awam", "demo", "--out", str(out), "--calibration-scenes",
                           str(n_calibration)], cwd=ROOT, capture_output=True, text=True, timeout=2400)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    for step in ("1/5 export", "2/5 verify", "3/5 trace", "4/5 calibrate", "5/5 plan"):
        assert step in proc.stdout
    n_scenes = len(list((ROOT / "scenes" / "fixtures").glob("*.npz")))
    assert f"runtime equals the offline replay on {n_scenes}/{n_scenes} scenes" in proc.stdout
    summary = proc.stdout.split("=== summary")[-1]  # references beside the policies, a legend, a conclusion
    for row in ("expert", "constant velocity", "hard brake", "fixed B15", " *", "legend:", "E[C]", "conclusion: "):
        assert row in summary, row
    assert "cross-validated" in proc.stdout
    for picture in ("frontier.png", "exit_histogram.png", "plans.png"):
        assert (out / picture).stat().st_size > 10_000
    manifest = json.loads((out / "bundle" / "manifest.json").read_text())
    assert manifest["eta"]["provenance"]["source"] == "calibration"
    assert manifest["eta"]["provenance"]["scene_count"] == n_calibration  # calibrated on the generated scenes
    assert manifest["latency_profile"]["source"]["scene_count"] == n_calibration
    assert len(list((out / "calibration_scenes").glob("val-*.npz"))) == n_calibration
    assert "calibration did not see" in summary
    calibration = json.loads((out / "calibration.json").read_text())
    assert calibration["choice"]["latency_ms"] <= manifest["eta"]["provenance"]["budget_ms"] + 1e-9
    # the demo signs with a throwaway key in its out dir and trusts only that key (issue 14)
    from runtime.bundle import load_bundle

    assert load_bundle(out / "bundle", trusted_keys=[out / "keys" / "demo.pub"]).trust.verified
