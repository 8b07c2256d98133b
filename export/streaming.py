"""Streaming export: a composed checkpoint (models/composed.py) -> a bundle, never the whole model in memory.

The model is built on the meta device. Resident for the whole export: the DiT's non-block parts (patch,
text and time embeddings), the heads, the scorer and the image/text encoders (~0.3 B parameters for the
real preset). The DiT blocks are loaded one segment at a time from the memory-mapped shards (LoRA merged
per tensor as it is read, cast to the export dtype), the segment runs once in PyTorch on the hidden state
the previous segment produced (that output is the next segment's input and the fixture), is exported
with that output as its reference, and its blocks go back to the meta device before the next segment
loads. Peak memory is therefore about the largest segment's weights times the exporter's copies (the
tracer's folded weight transposes and the reloaded ONNX proto), plus the resident parts.

Fixtures: every graph's PyTorch inputs/outputs on fixture frame 0, chained as the runtime chains them
(`fixture_graphs` limits which are written, e.g. for a full-size bundle verified on a CPU), and end-to-end
plans in trace and full mode derived from the same streamed PyTorch run (the reference planner would need
the whole model at once): trace = every exit's trajectory, components and Q, best Q wins (earliest on
ties); full = the last exit. The manifest's model object records `dtype` and the composed pieces' sha256.
"""
from __future__ import annotations

import hashlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from export.bundle_writer import (END_TO_END_TOLERANCES, FIXTURE_SEED_BASE, FIXTURES_FORMAT, TOLERANCES,
                                  BundleSummary, caption_spec, graph_entry, graph_row, prepare_out_dir,
                                  write_manifest, write_plan_fixture, _progress)
from export.graphs import (GraphSpec, HeadGraph, ImageEncoderGraph, PrologueGraph, ScorerImageGraph, ScorerTrajGraph,
                           SegmentGraph, head_name, segment_name)
from export.onnx_export import DEFAULT_OPSET, export_graph, file_sha256
from export.precision import DTYPES, END_TO_END_TOLERANCES_FP16, TOLERANCES_FP16, half_targets, to_half
from export.reference import frame_inputs, random_frame, text_context
from export.text_table import CaptionTable, check_table, model_caption_table, write_table
from models.awam import AdaptiveWAM, build_component
from models.composed import ComposedSource, meta_model

BACKBONE_RESIDENT = ("patch_embedding", "text_embedding", "time_embedding", "time_projection", "head")
STREAMING_EXTERNAL_THRESHOLD_BYTES = 256 * 2**20
"""Graphs above this get external data in a streaming export: the checks of an inline graph (checker,
shape inference, IO read-back) each hold another full copy of its weights (measured: +4.2 GiB peak for one
655 MB fp32 real-width block inline), an external one's only the graph proto."""


def peak_rss_bytes() -> int:
    """This process's peak resident set (ru_maxrss, Linux kibibytes) in bytes."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def streaming_model(source: ComposedSource, dtype: str = "fp32") -> AdaptiveWAM:
    """The AdaptiveWAM of `source` with every resident part loaded and the DiT blocks on the meta device
    (in the export dtype's module classes, ready for `load_blocks`)."""
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    cfg = source.cfg
    model = meta_model(cfg)
    if model.image_encoder is None:
        raise ValueError(f"preset '{cfg.name}': {model.image_encoder_missing}")
    missing = [name for name in source.external if name != "text_encoder"]
    if missing:
        raise ValueError(f"no piece of the composed checkpoint holds {missing} (the Wan2.2 VAE needs --vae FILE)")
    for name in ("image_encoder", "text_encoder", "heads", "scorer"):
        # components with buffers (diffusion schedules, tables) are built for real; the rest (the VAE) stay
        # on the meta device and are filled by assignment
        if getattr(model, name) is not None and any(True for _ in getattr(model, name).buffers()):
            setattr(model, name, build_component(cfg, name))
    if dtype == "fp16":
        for part in half_targets(model):
            to_half(part)
    for name in ("image_encoder", "text_encoder", "heads", "scorer"):
        if getattr(model, name) is not None:
            source.load_module(getattr(model, name), f"{name}.")
    for name in BACKBONE_RESIDENT:
        source.load_module(getattr(model.backbone, name), f"backbone.{name}.")
    return model.eval()


def load_blocks(model: AdaptiveWAM, source: ComposedSource, first: int, last: int) -> None:
    """Read blocks first+1 .. last (1-based) from the shards into the model (LoRA merged)."""
    for i in range(first, last):
        source.load_module(model.backbone.blocks[i], f"backbone.blocks.{i}.")


def free_blocks(model: AdaptiveWAM, first: int, last: int) -> None:
    for i in range(first, last):
        model.backbone.blocks[i].to_empty(device="meta")


def composed_source_string(paths: dict) -> str:
    """'composed adapter=<sha256> dit=<sha256> ...' binding every piece by content (a directory's digest is
    the sha256 over 'name\0sha256\n' of its files in name order, docs/bundle.md)."""
    parts = []
    for name in sorted(paths):
        path = Path(paths[name])
        if path.is_dir():
            digest = hashlib.sha256()
            for file in sorted(p for p in path.iterdir() if p.is_file()):
                digest.update(f"{file.name}\0{file_sha256(file)}\n".encode())
            parts.append(f"{name}={digest.hexdigest()}")
        else:
            parts.append(f"{name}={file_sha256(path)}")
    return "composed " + " ".join(parts)


def _np(outputs: dict) -> dict:
    return {k: v.detach().float().numpy().copy() if v.is_floating_point() else v.detach().numpy().copy()
            for k, v in outputs.items()}


def write_streaming_bundle(source: ComposedSource, out_dir, *, source_string: str, dtype: str = "fp32",
                           text_table: CaptionTable | None = None,
                           eta: float = 90.0, plan_fixtures: bool = True, fixture_graphs=None,
                           external: str = "auto", external_threshold_bytes: int = STREAMING_EXTERNAL_THRESHOLD_BYTES,
                           opset: int = DEFAULT_OPSET, progress_stream=sys.stderr) -> BundleSummary:
    """Export the composed model to a bundle at `out_dir`, one segment in memory at a time.

    text_table: the caption -> text-context table (export.text_table); required when the text encoder is
    external (umT5-XXL), else encoded here by the model's own (local) text encoder.
    fixture_graphs: names of the graphs whose per-graph fixtures are written (None: all).
    plan_fixtures: write the trace/full end-to-end fixtures of frame 0.
    """
    start = time.monotonic()
    out_dir = Path(out_dir)
    if not np.isfinite(eta):
        raise ValueError(f"eta must be a finite number, got {eta}")
    cfg = source.cfg
    prepare_out_dir(out_dir)
    root = out_dir.resolve()
    model = streaming_model(source, dtype)
    text_table = check_table(model_caption_table(model) if text_table is None else text_table, cfg, "text table")
    tolerances = TOLERANCES_FP16 if dtype == "fp16" else TOLERANCES
    frame = random_frame(cfg, FIXTURE_SEED_BASE)
    x = frame_inputs(cfg, frame)
    summary = BundleSummary(out_dir=root)
    summary.peak_rss = {}
    entries, cases = {}, {}
    total = 3 + 2 * len(cfg.exits) + 1
    known = set()
    from awam.progress import bar

    pbar = None if progress_stream is None else bar(total, "export", progress_stream)

    def export(spec: GraphSpec, inputs: dict) -> dict:
        _progress(pbar, len(entries), f"graph {spec.name}")
        t0 = time.monotonic()
        tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in inputs.items()}
        # the tracer's own run is the PyTorch reference: one forward per graph, not two
        exported = export_graph(spec.module, tensors, list(spec.output_names), root / "graphs" / f"{spec.name}.onnx",
                                dynamic_dims=spec.dynamic_dims, opset=opset, external=external,
                                external_threshold_bytes=external_threshold_bytes, reference_outputs="trace")
        out_tuple = exported.traced_outputs
        entries[spec.name] = graph_entry(root, exported, tolerances[spec.kind])
        summary.graphs.append(graph_row(spec, exported, entries[spec.name], time.monotonic() - t0))
        summary.peak_rss[spec.name] = peak_rss_bytes()
        outputs = _np(dict(zip(spec.output_names, out_tuple)))
        cases[spec.name] = ({k: np.asarray(v) for k, v in inputs.items()}, outputs)
        known.add(spec.name)
        return outputs

    latent = export(GraphSpec("image_encoder", "image_encoder", ImageEncoderGraph(model)),
                    {"image": x["backbone_image"]})["latent"]
    model.image_encoder.to_empty(device="meta")  # the VAE (0.7 B values with its decoder) is not needed again
    source.release_vae()
    prologue = export(GraphSpec("prologue", "prologue", PrologueGraph(model)),
                      {"latent": latent, "video_noise": x["video_noise"],
                       "text_context": text_context(text_table, x["caption"], cfg.text.n_tokens)})
    feature = export(GraphSpec("scorer_image", "scorer_image", ScorerImageGraph(model)),
                     {"image": x["scorer_image"]})["image_feature"]
    hidden, previous, trajectories = prologue["hidden"], 0, []
    for exit_block in cfg.exits:
        load_blocks(model, source, previous, exit_block)
        spec = GraphSpec(segment_name(previous, exit_block), "segment", SegmentGraph(model, previous, exit_block))
        hidden = export(spec, {"hidden": hidden, "e0": prologue["e0"], "context": prologue["context"]})["hidden_out"]
        del spec
        free_blocks(model, previous, exit_block)
        trajectory = export(GraphSpec(head_name(exit_block), "head", HeadGraph(model, exit_block)), {
            "hidden": hidden, "ego_status": x["ego_status"], "history": x["history"],
            "noise_init": x[f"head_noise_init/{exit_block}"][None],
            "noise_steps": x[f"head_noise_steps/{exit_block}"][None]})["trajectory"]
        trajectories.append(trajectory[0])
        previous = exit_block
    components = export(GraphSpec("scorer_traj", "scorer_traj", ScorerTrajGraph(model)),
                        {"image_feature": feature, "trajectories": np.stack(trajectories)})["components"]

    extra = {"dtype": dtype, "export": "streaming"}
    text = write_table(root, text_table, cfg.text.n_tokens, caption_spec(cfg))
    manifest = write_manifest(root, cfg, entries, source=source_string, eta=eta, opset=opset, text=text,
                              extra_model=extra)
    summary.manifest_sha256 = manifest["manifest_sha256"]

    fixtures = root / "fixtures"
    fixtures.mkdir(exist_ok=True)
    e2e = dict(END_TO_END_TOLERANCES_FP16 if dtype == "fp16" else END_TO_END_TOLERANCES)
    index = {"format": FIXTURES_FORMAT, "version": 1, "graphs": {}, "plans": [], "tolerances": e2e}
    wanted = known if fixture_graphs is None else set(fixture_graphs)
    unknown = sorted(wanted - known)
    if unknown:
        raise ValueError(f"fixture graphs {unknown} are not graphs of this bundle (known: {sorted(known)})")
    for name, (inputs, outputs) in cases.items():
        if name in wanted:
            rel = f"fixtures/graph_{name}.npz"
            np.savez(root / rel, **{f"in/{k}": v for k, v in inputs.items()},
                     **{f"out/{k}": v for k, v in outputs.items()})
            index["graphs"][name] = rel
    if plan_fixtures:
        for case, result in streamed_plans(cfg, trajectories, components):
            rel = f"fixtures/plan_{len(index['plans']):03d}.npz"
            write_plan_fixture(root / rel, frame, result)
            index["plans"].append({"name": f"frame0 {case}", "file": rel, "mode": case, "eta": None, "exit": None,
                                   "seed": frame.seed})
    (fixtures / "index.json").write_text(json.dumps(index, indent=1) + "\n", encoding="utf-8")
    summary.fixture_plans = len(index["plans"])

    _progress(pbar, total, "validating with runtime.bundle")
    from runtime.bundle import load_bundle

    load_bundle(root, allow_unsigned=True)  # unsigned until `awam export --key` / `awam sign` signs it
    summary.seconds = time.monotonic() - start
    return summary


def streamed_plans(cfg, trajectories, components):
    """[(mode, PlanResult)] for 'trace' and 'full' from the streamed per-exit trajectories [8, 3] and the
    scorer's components [N, 6] (models.planner's rules: best Q, earliest on ties)."""
    from models.gamma import q_value
    from models.planner import Attempt, PlanResult, select_adaptive

    attempts = [Attempt(exit_block, np.asarray(t, dtype=np.float32), np.asarray(c, dtype=np.float32),
                        float(q_value(torch.from_numpy(np.asarray(c, dtype=np.float32)), cfg.gamma)))
                for exit_block, t, c in zip(cfg.exits, trajectories, components)]
    _, best = select_adaptive([a.q for a in attempts], math.inf)
    trace = PlanResult(trajectory=attempts[best].trajectory, exit_block=attempts[-1].exit,
                       selected_exit=attempts[best].exit, attempts=attempts)
    last = attempts[-1]
    full = PlanResult(trajectory=last.trajectory, exit_block=last.exit, selected_exit=last.exit, attempts=[last])
    return [("trace", trace), ("full", full)]
