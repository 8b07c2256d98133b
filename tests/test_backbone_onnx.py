"""The backbone pieces export to ONNX and run in onnxruntime with the PyTorch numbers: a block segment
(compact modulation, real RoPE tables as inputs) and the time rows (the fp32 exact-reduction sinusoid)."""
from __future__ import annotations

import warnings

import numpy as np
import onnxruntime as ort
import pytest
import torch

from models.backbone import WanBackbone
from models.config import tiny
from models.timestep import sinusoidal_embedding, sinusoidal_embedding_float64


class Segment(torch.nn.Module):
    def __init__(self, backbone, first, last, n_first):
        super().__init__()
        self.backbone, self.first, self.last, self.n_first = backbone, first, last, n_first

    def forward(self, x, e0, context, cos, sin):
        return self.backbone.run_blocks(x, self.first, self.last, e0, self.n_first, context, cos, sin)


class Sinusoid(torch.nn.Module):
    def forward(self, t):
        return sinusoidal_embedding(t, 256)


def export(module, args, path, names):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), input_names=names, opset_version=18, dynamo=False)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def test_segment_exports_and_matches_pytorch(tmp_path):
    cfg = tiny()
    torch.manual_seed(0)
    model = WanBackbone(cfg.backbone).eval()
    gen = torch.Generator().manual_seed(2)
    h, w = cfg.camera.latent_hw
    latent = torch.randn(1, cfg.backbone.in_dim, cfg.camera.latent_frames, h, w, generator=gen)
    with torch.no_grad():
        x, grid = model.patchify(latent)
        _, e0 = model.time_rows(cfg.noise.timestep)
        context = model.embed_text(torch.randn(1, cfg.text.n_tokens, cfg.backbone.text_dim, generator=gen))
        cos, sin = model.rope(grid)
        segment = Segment(model, 5, 9, grid[1] * grid[2])
        expected = segment(x, e0, context, cos, sin).numpy()
    inputs = dict(x=x, e0=e0, context=context, cos=cos, sin=sin)
    session = export(segment, tuple(inputs.values()), tmp_path / "segment.onnx", list(inputs))
    got = session.run(None, {k: v.numpy() for k, v in inputs.items()})[0]
    assert np.abs(got - expected).max() < 1e-4
    assert np.abs(got - x.numpy()).max() > 1e-2


def test_exported_sinusoid_keeps_fp32_exactness(tmp_path):
    t = np.concatenate([np.arange(0, 1000), [0.5, 123.25]]).astype(np.float32)
    session = export(Sinusoid(), (torch.zeros(len(t)),), tmp_path / "sinusoid.onnx", ["t"])
    got = session.run(None, {"t": t})[0]
    assert np.abs(got - sinusoidal_embedding_float64(t.astype(np.float64), 256)).max() < 1e-6


def test_segment_graph_after_onnxruntime_fusions_has_no_modulation_or_rope_shuffles(tmp_path):
    """Issue 12: the time rows are one Gather of one row per latent frame + one Split per block (no
    first-frame split/concat, no per-row Squeeze/Split chains, no [6, L, D] per-token table), RoPE is a
    pair-swap MatMul (no pair unflatten/stack) and the exporter writes the FFN's tanh-GELU in the form
    onnxruntime fuses, so after onnxruntime's own graph optimisation a block is at most 92 nodes (143
    before, most of the rest free Reshape/Squeeze views) with one FastGelu and no Concat, Sub or Tanh."""
    import collections

    import onnx

    from export.onnx_export import export_graph

    cfg = tiny()
    torch.manual_seed(0)
    model = WanBackbone(cfg.backbone).eval()
    h, w = cfg.camera.latent_hw
    latent = torch.randn(1, cfg.backbone.in_dim, cfg.camera.latent_frames, h, w, generator=torch.Generator().manual_seed(3))
    blocks = 2
    with torch.no_grad():
        x, grid = model.patchify(latent)
        _, e0 = model.time_rows(cfg.noise.timestep)
        context = torch.randn(1, cfg.backbone.text_len, cfg.backbone.dim, generator=torch.Generator().manual_seed(4))
        cos, sin = model.rope(grid)
    inputs = dict(x=x, e0=e0, context=context, cos=cos, sin=sin)
    segment = Segment(model, 0, blocks, grid[1] * grid[2])
    with torch.no_grad():
        expected = segment(*inputs.values()).numpy()
    export_graph(segment, inputs, ["out"], tmp_path / "s.onnx")
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED  # what bundles save
    options.optimized_model_filepath = str(tmp_path / "s.opt.onnx")
    session = ort.InferenceSession(str(tmp_path / "s.onnx"), options, providers=["CPUExecutionProvider"])
    got = session.run(None, {k: v.numpy() for k, v in inputs.items()})[0]
    assert np.abs(got - expected).max() < 1e-4
    optimized = onnx.shape_inference.infer_shapes(onnx.load(options.optimized_model_filepath))
    ops = collections.Counter(n.op_type for n in optimized.graph.node)
    assert sum(ops.values()) <= 92 * blocks, ops
    assert ops["Concat"] == ops["Sub"] == ops["Tanh"] == 0, ops
    assert ops["Gather"] == ops["Split"] == ops["FastGelu"] == blocks, ops
    shapes = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim] for v in optimized.graph.value_info}
    gathered = [shapes.get(n.output[0]) for n in optimized.graph.node if n.op_type == "Gather"]
    assert gathered == [[6, cfg.camera.latent_frames, cfg.backbone.dim]] * blocks, gathered  # a row per frame
    assert ops["MatMul"] == 4 * blocks, ops  # per block: 2 attention products (1 more is fused) + 2 RoPE swaps


def test_exporter_writes_tanh_gelu_in_the_form_onnxruntime_fuses_and_leaves_exact_gelu(tmp_path):
    """export_graph rewrites the tracer's nine-op tanh-GELU to Pow(x, 3) ... (x * 0.5) * (1 + tanh): still
    standard opset-18 ops in the file, one FastGelu after onnxruntime's fusions, the PyTorch numbers; the
    exact (erf) GELU is not touched."""
    import collections

    import onnx

    from export.onnx_export import export_graph

    x = torch.linspace(-6, 6, 3 * 64).reshape(3, 64)
    for approximate, expect_pow in (("tanh", 1), ("none", 0)):
        path = tmp_path / f"gelu_{approximate}.onnx"
        module = torch.nn.Sequential(torch.nn.Linear(64, 64), torch.nn.GELU(approximate=approximate),
                                     torch.nn.Linear(64, 8)).eval()  # (a fused node cannot be a graph output)
        export_graph(module, {"x": x}, ["y"], path)  # runs the bundle's graph contract check
        ops = collections.Counter(n.op_type for n in onnx.load(str(path)).graph.node)
        assert ops["Pow"] == expect_pow, ops
        options = ort.SessionOptions()
        options.optimized_model_filepath = str(tmp_path / f"gelu_{approximate}.opt.onnx")
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        fused = collections.Counter(n.op_type for n in onnx.load(options.optimized_model_filepath).graph.node)
        assert fused["FastGelu"] == expect_pow and fused["Tanh"] == 0, fused
        with torch.no_grad():
            expected = module(x).numpy()
        assert np.abs(session.run(None, {"x": x.numpy()})[0] - expected).max() < 2e-6
