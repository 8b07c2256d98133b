"""Write a bundle directory (docs/bundle.md): graphs, the text-context table, manifest.json, fixtures.

`write_bundle(model, out_dir, source=...)` writes the caption -> text-context table (export.text_table:
every caption encoded once; the model's own text encoder, or `text_table` for an external one), exports
every graph of `export.graphs.build_graphs(model)`,
reads each file's IO signature, sha256 and size back from disk, records fixtures (per-graph PyTorch
inputs/outputs on fixture frame 0; end-to-end reference plans in every mode on each fixture frame),
signs the manifest, and finally loads the result with `runtime.bundle.load_bundle`, so a bundle that the
runtime would refuse is never reported as written.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

from export.graphs import build_graphs
from export.onnx_export import (DEFAULT_EXTERNAL_THRESHOLD_BYTES, DEFAULT_OPSET, export_graph, file_sha256,
                                file_size)
from export.reference import (Frame, frame_plan_cases, graph_cases, plan_cases, preprocessing_spec, random_frame,
                              reference_plan)
from export.out_dir import BundleWriteError, check_out_dir
from export.text_table import CaptionTable, check_table, model_caption_table, write_table
from runtime.manifest import FORMAT, SCHEMA_VERSION, sign

FIXTURES_FORMAT = "adaptive-wam-fixtures"
FIXTURE_SEED_BASE = 0
"""Fixture frame k uses noise/frame seed FIXTURE_SEED_BASE + k (verify's fresh seeds start at 1000)."""

TOLERANCES = {
    "image_encoder": {"atol": 1e-4, "rtol": 1e-4},
    "prologue": {"atol": 1e-4, "rtol": 1e-4},
    "segment": {"atol": 1e-4, "rtol": 1e-4},
    "head": {"atol": 2e-3, "rtol": 1e-4},
    "scorer_image": {"atol": 1e-4, "rtol": 1e-4},
    "scorer_traj": {"atol": 1e-5, "rtol": 1e-4},
    "video_prologue": {"atol": 1e-4, "rtol": 1e-4},
    "video_head": {"atol": 1e-4, "rtol": 1e-4},
    "image_decoder": {"atol": 1e-4, "rtol": 1e-4},
}
"""Per-graph-kind parity tolerances written to the manifest (|ort - torch| <= atol + rtol * |torch|).

fp32 CPU parity of tiny measured 1e-8..2e-6 on every graph except the heads (five unrolled DDIM steps,
outputs up to ~65 m): up to 1.6e-4 m. The heads' atol (metres) stays 5x below the end-to-end trajectory
tolerance of 0.01 m; scorer_traj's (components in [0, 1]) keeps a Q error far below 0.05 points."""

END_TO_END_TOLERANCES = {"trajectory_m": 0.01, "q_points": 0.05}




@dataclass
class GraphRow:
    name: str
    kind: str
    parameters: int
    """Weight values stored in the graph file (initializer elements, constant tables included)."""
    size: int
    """Bytes on disk, .onnx plus external data."""
    seconds: float


@dataclass
class BundleSummary:
    out_dir: Path
    graphs: list[GraphRow] = field(default_factory=list)
    fixture_plans: int = 0
    seconds: float = 0.0
    manifest_sha256: str = ""

    @property
    def total_size(self) -> int:
        return sum(r.size for r in self.graphs)

    def table(self) -> str:
        lines = [f"{'graph':<16} {'kind':<13} {'parameters':>11} {'file size':>12} {'export s':>9}"]
        for r in self.graphs:
            lines.append(f"{r.name:<16} {r.kind:<13} {r.parameters:>11,} {_mib(r.size):>12} {r.seconds:>9.1f}")
        lines.append(f"{'total':<16} {'':<13} {sum(r.parameters for r in self.graphs):>11,} "
                     f"{_mib(self.total_size):>12} {self.seconds:>9.1f}")
        return "\n".join(lines)


def _mib(size: int) -> str:
    return f"{size / 2**20:.2f} MiB"


def prepare_out_dir(out_dir: Path) -> None:
    """Create `out_dir`, or empty an existing bundle's own entries; refuse a non-empty non-bundle dir."""
    out_dir = Path(out_dir)
    if check_out_dir(out_dir):
        for entry in ("graphs", "fixtures", "text"):
            if (out_dir / entry).is_symlink():
                raise BundleWriteError(f"{out_dir / entry}: is a symbolic link; refusing to clear it")
            shutil.rmtree(out_dir / entry, ignore_errors=True)
        (out_dir / "manifest.json").unlink()
        (out_dir / "signature.json").unlink(missing_ok=True)  # it signed the manifest just removed
    out_dir.mkdir(parents=True, exist_ok=True)


def _file_entry(root: Path, path: Path) -> dict:
    return {"file": path.relative_to(root).as_posix(), "sha256": file_sha256(path), "size": file_size(path)}


def _stored_parameters(path: Path) -> int:
    model = onnx.load(str(path), load_external_data=False)
    count = 0
    for tensor in model.graph.initializer:
        n = 1
        for d in tensor.dims:
            n *= d
        count += n
    return count


def graph_entry(root: Path, exported, tolerance: dict) -> dict:
    """The manifest's entry for one exported graph (file, hashes, IO signature, tolerance)."""
    entry = _file_entry(root, exported.path)
    entry["external_data"] = [_file_entry(root, p) for p in exported.external_data]
    entry["inputs"] = [t.to_dict() for t in exported.inputs]
    entry["outputs"] = [t.to_dict() for t in exported.outputs]
    entry["tolerance"] = dict(tolerance)
    return entry


def graph_row(spec, exported, entry: dict, seconds: float) -> GraphRow:
    return GraphRow(spec.name, spec.kind, _stored_parameters(exported.path),
                    entry["size"] + sum(e["size"] for e in entry["external_data"]), seconds)


def _producer() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    import onnxruntime
    import torch

    try:
        awam_version = version("adaptive-wam")
    except PackageNotFoundError:
        awam_version = "unknown"
    return {"torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__,
            "adaptive_wam": awam_version}


def _progress(pbar, done: int, label: str) -> None:
    """Move the export's bar (awam.progress; None: no bar) to `done` steps, showing what runs next."""
    if pbar is None:
        return
    pbar.set_postfix_str(label, refresh=False)
    pbar.update(done - pbar.n)
    if pbar.n >= pbar.total:
        pbar.close()


def write_bundle(model, out_dir, *, source: str, eta: float = 90.0, fixture_frames: int = 2,
                 external: str = "auto", external_threshold_bytes: int = DEFAULT_EXTERNAL_THRESHOLD_BYTES,
                 opset: int = DEFAULT_OPSET, progress_stream=sys.stderr, release: int = 1,
                 signing_key=None, text_table: CaptionTable | None = None, with_video: bool = False) -> BundleSummary:
    """Export `model` (an AdaptiveWAM) to a bundle at `out_dir` and return what was written.

    source: the manifest's model.source ('checkpoint <sha256>' or 'random-init:PRESET:SEED').
    eta: the default threshold (provenance 'default'). fixture_frames: K seeded frames for the end-to-end
    fixtures (0 records per-graph fixtures only). external: 'auto' (external data above the threshold),
    'always' or 'never'. release: the manifest's release version (runtime.release). signing_key: an
    Ed25519 private key (or PEM path) to sign the bundle with (runtime.signing); None leaves it unsigned.
    text_table: the caption table (required when the model's text encoder is external, e.g. umT5-XXL;
    otherwise built from the model's text encoder). with_video: add the video graphs and the manifest's
    `video` block (docs/bundle.md).
    """
    start = time.monotonic()
    out_dir = Path(out_dir)
    if not np.isfinite(eta):
        raise ValueError(f"eta must be a finite number, got {eta}")
    if fixture_frames < 0:
        raise ValueError(f"fixture_frames must be >= 0, got {fixture_frames}")
    prepare_out_dir(out_dir)
    root = out_dir.resolve()
    cfg = model.cfg
    if text_table is None:
        text_table = model_caption_table(model)
    text_table = check_table(text_table, cfg, "text table")
    graphs = build_graphs(model, with_video=with_video)
    frames = [random_frame(cfg, FIXTURE_SEED_BASE + k) for k in range(max(fixture_frames, 1))]
    cases = graph_cases(graphs, cfg, frames[0], text_table)
    e2e = plan_cases(cfg.exits, eta) if fixture_frames else []
    total = len(graphs) + len(frames[:fixture_frames]) * (len(e2e) + 1) + 1
    done = 0
    summary = BundleSummary(out_dir=root)
    from awam.progress import bar

    pbar = None if progress_stream is None else bar(total, "export", progress_stream)

    entries = {}
    for spec in graphs:
        _progress(pbar, done, f"graph {spec.name}")
        t0 = time.monotonic()
        inputs, _ = cases[spec.name]
        import torch

        exported = export_graph(spec.module, {k: torch.from_numpy(v) for k, v in inputs.items()},
                                list(spec.output_names), root / "graphs" / f"{spec.name}.onnx",
                                dynamic_dims=spec.dynamic_dims, opset=opset, external=external,
                                external_threshold_bytes=external_threshold_bytes)
        entries[spec.name] = graph_entry(root, exported, TOLERANCES[spec.kind])
        summary.graphs.append(graph_row(spec, exported, entries[spec.name], time.monotonic() - t0))
        done += 1

    manifest = write_manifest(root, cfg, entries, source=source, eta=eta, opset=opset,
                              text=write_table(root, text_table, cfg.text.n_tokens, caption_spec(cfg)),
                              release=release, extra={"video": video_block(cfg)} if with_video else None)
    summary.manifest_sha256 = manifest["manifest_sha256"]

    fixtures = root / "fixtures"
    fixtures.mkdir(exist_ok=True)
    index = {"format": FIXTURES_FORMAT, "version": 1, "graphs": {}, "plans": [],
             "tolerances": dict(END_TO_END_TOLERANCES)}
    for name, (inputs, outputs) in cases.items():
        rel = f"fixtures/graph_{name}.npz"
        np.savez(root / rel, **{f"in/{k}": v for k, v in inputs.items()},
                 **{f"out/{k}": v for k, v in outputs.items()})
        index["graphs"][name] = rel
    for k, frame in enumerate(frames[:fixture_frames]):
        for case in frame_plan_cases(model, frame, e2e, text_table):
            _progress(pbar, done, f"plan frame {k} {case.name}")
            rel = f"fixtures/plan_{len(index['plans']):03d}.npz"
            write_plan_fixture(root / rel, frame, reference_plan(model, frame, case, text_table))
            index["plans"].append({"name": f"frame{k} {case.name}", "file": rel, "mode": case.mode,
                                   "eta": case.eta, "exit": case.exit, "seed": frame.seed})
            done += 1
        done = len(graphs) + (k + 1) * (len(e2e) + 1)
    (fixtures / "index.json").write_text(json.dumps(index, indent=1) + "\n", encoding="utf-8")
    summary.fixture_plans = len(index["plans"])

    _progress(pbar, done, "saving onnxruntime-optimized graphs")
    from runtime.bundle import load_bundle
    from runtime.optimized import save_optimized_graphs
    from runtime.signing import load_private_key, write_signature

    save_optimized_graphs(root)  # sessions then load without graph optimisation (cold start); before signing
    _progress(pbar, done, "signing and validating with runtime.bundle")
    manifest = json.loads((root / "manifest.json").read_text(encoding="utf-8"))
    if signing_key is None:
        summary.manifest_sha256 = load_bundle(root, allow_unsigned=True).manifest_sha256
    else:
        key = signing_key if hasattr(signing_key, "sign") else load_private_key(signing_key)
        write_signature(root, manifest, key)
        summary.manifest_sha256 = load_bundle(root, trusted_keys=[key.public_key()]).manifest_sha256
    _progress(pbar, total, "done")
    summary.seconds = time.monotonic() - start
    return summary


def caption_spec(cfg) -> dict:
    """The manifest's text.caption block (runtime.text builds every caption from it)."""
    return {"speed_bands_mps": [float(b) for b in cfg.caption_speed_bands_mps],
            "turn_threshold_m": float(cfg.caption_turn_threshold_m),
            "max_speed_mps": float(cfg.caption_max_speed_mps)}


def write_manifest(root: Path, cfg, entries: dict, *, source: str, eta: float, opset: int, text: dict,
                   extra_model: dict | None = None, release: int = 1, extra: dict | None = None) -> dict:
    """Assemble, sign and write manifest.json for the graph `entries` ({name: file entry}); returns it.

    text: the manifest's text block (export.text_table.write_table). extra_model: more fields of the
    manifest's `model` object (the streaming export adds its dtype). release: the manifest's release
    version (runtime.release; the vehicle refuses an older one than it last ran). extra: more top-level
    manifest fields (the `video` block of a --with-video export)."""
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "format": FORMAT,
        "model": {"config": cfg.to_dict(), "source": source, **(extra_model or {})},
        "exits": list(cfg.exits),
        "video_noise": {"s_star": cfg.noise.s_star, "index_base": cfg.noise.index_base,
                        "sampling_steps": cfg.noise.sampling_steps, "timestep": float(cfg.noise.timestep),
                        "sigma": float(cfg.noise.sigma)},
        "eta": {"value": float(eta), "provenance": {"source": "default"}},
        "gamma": {"multiplicative": list(cfg.gamma.multiplicative),
                  "weighted": [[name, float(w)] for name, w in cfg.gamma.weighted]},
        "preprocessing": preprocessing_spec(cfg),
        "text": text,
        "graphs": entries,
        "opset": opset,
        "producer": _producer(),
        "noise_policy": {"generator": "numpy.random.default_rng(seed)", "order": "docs/contracts.md"},
        "latency_profile": None,
        "release": {"version": int(release)},
        **(extra or {}),
    }
    manifest = sign(json.loads(json.dumps(manifest)))  # plain JSON types (tuples -> lists) before signing
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    return manifest


def video_block(cfg) -> dict:
    """The manifest's `video` block: the sampler the runtime runs with the video graphs."""
    from models.flow_matching import sampling_schedule

    timesteps, sigmas = sampling_schedule(cfg.noise)
    return {"solver": "euler", "guidance": float(cfg.noise.guidance), "timesteps": [int(t) for t in timesteps],
            "sigmas": [float(v) for v in sigmas], "uncond_text_context": "zeros",
            "future_frames_s": [2.0, 4.0]}


def write_plan_fixture(path: Path, frame: Frame, result) -> None:
    """One end-to-end case: the raw frame and the reference planner's result (runtime.fixtures_check keys)."""
    np.savez(path, image=frame.image, ego_history=frame.ego_history, command=frame.command,
             trajectory=np.asarray(result.trajectory, dtype=np.float32),
             exit_block=np.int64(result.exit_block), selected_exit=np.int64(result.selected_exit),
             attempt_exits=np.array([a.exit for a in result.attempts], dtype=np.int64),
             attempt_q=np.array([a.q for a in result.attempts], dtype=np.float64),
             attempt_components=np.stack([np.asarray(a.components, dtype=np.float32) for a in result.attempts]),
             attempt_trajectories=np.stack([np.asarray(a.trajectory, dtype=np.float32) for a in result.attempts]))


def bundle_size(out_dir) -> int:
    """Bytes of every regular file under the bundle directory."""
    total = 0
    for dirpath, _, files in os.walk(out_dir):
        for name in files:
            total += os.path.getsize(os.path.join(dirpath, name))
    return total
