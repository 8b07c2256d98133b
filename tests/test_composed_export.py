"""Composed checkpoints (official DiT shards + a peft LoRA adapter + the planner file) and streaming export.

The LoRA merge is checked against peft itself (the adapter is built and saved by peft, the unmerged peft
model is the reference); every piece is refused, naming the file and the key, before anything is traced;
and a real-width (dim 3072, ffn 14336, 24 heads) 2-block model exports streaming and its bundle replays
its own PyTorch fixtures through the torch-free runtime.
"""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from models.backbone import WanBackbone
from models.composed import ComposedSource
from models.config import HeadConfig, ScorerConfig, tiny, wan22_real_width
from models.peft_adapter import LoraAdapter
from models.official_layout import write_planner_file, write_random_composed
from models.safetensors_loader import INDEX_NAME, CheckpointError, save_sharded_state_dict

pytestmark = pytest.mark.usefixtures("torch_one_thread")
ROOT = Path(__file__).resolve().parents[1]


def two_block_tiny():
    cfg = tiny()
    return dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, num_layers=2), exits=(1, 2))


def peft_adapter(backbone, directory, **config):
    """Wrap `backbone` with peft (non-zero B: init_lora_weights=False), save the adapter, return the model."""
    from peft import LoraConfig, get_peft_model

    config = {"r": 4, "lora_alpha": 8, "target_modules": ["q", "k", "v", "o"], "init_lora_weights": False, **config}
    model = get_peft_model(backbone, LoraConfig(**config)).eval()
    model.save_pretrained(str(directory))
    return model


@pytest.fixture()
def composed_tiny(tmp_path):
    """A 2-block tiny model as shipped: bf16-free fp32 DiT shards, a peft adapter, the planner file; plus
    the unmerged peft model that the merge must reproduce."""
    cfg = two_block_tiny()
    torch.manual_seed(0)
    backbone = WanBackbone(cfg.backbone).eval()
    for p in backbone.parameters():  # non-zero everywhere (the fresh output head is zero)
        p.data.add_(torch.randn_like(p) * 0.01)
    base = {k: v.clone() for k, v in backbone.state_dict().items()}
    save_sharded_state_dict(base, tmp_path / "dit", max_shard_bytes=sum(v.numel() * 4 for v in base.values()) // 3)
    torch.manual_seed(1)
    peft_model = peft_adapter(backbone, tmp_path / "adapter", use_rslora=False)
    write_planner_file(cfg, 0, tmp_path / "planner.safetensors")
    return cfg, tmp_path, peft_model


def test_lora_merge_equals_the_unmerged_peft_model(composed_tiny):
    cfg, root, peft_model = composed_tiny
    source = ComposedSource(cfg, dit=root / "dit", planner=root / "planner.safetensors", adapter=root / "adapter")
    assert len(source.lora_modules) == 2 * 2 * 4  # 2 blocks x (self, cross) x (q, k, v, o)
    merged = WanBackbone(cfg.backbone).eval()
    merged.load_state_dict({k: source.tensor("backbone." + k) for k in merged.state_dict()})
    torch.manual_seed(2)
    latent = torch.randn(1, cfg.backbone.in_dim, 3, 8, 8)
    context = torch.randn(1, 5, cfg.backbone.text_dim)
    with torch.no_grad():
        want = peft_model(latent, 870.0, context)
        got = merged(latent, 870.0, context)
        base = peft_model.get_base_model()
        with peft_model.disable_adapter():
            plain = base(latent, 870.0, context)
    assert (want - plain).abs().max() > 1e-3  # the adapter changes the function, so the check has teeth
    torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-4)


def test_rslora_scale_is_alpha_over_sqrt_r(tmp_path):
    cfg = two_block_tiny()
    torch.manual_seed(0)
    backbone = WanBackbone(cfg.backbone).eval()
    peft_model = peft_adapter(backbone, tmp_path, r=4, lora_alpha=6, use_rslora=True)
    assert LoraAdapter(tmp_path).scale == pytest.approx(6 / 2)
    layer = peft_model.base_model.model.blocks[0].self_attn.q
    want = layer.get_delta_weight("default")
    torch.testing.assert_close(LoraAdapter(tmp_path).delta("blocks.0.self_attn.q"), want)


def _drop_key(shard_dir: Path, key: str) -> Path:
    index = json.loads((shard_dir / INDEX_NAME).read_text())
    shard = index["weight_map"].pop(key)
    with safe_open(str(shard_dir / shard), "pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys() if k != key}
    save_file(tensors, str(shard_dir / shard))
    index.pop("metadata")
    (shard_dir / INDEX_NAME).write_text(json.dumps(index))
    return shard_dir / INDEX_NAME


def test_missing_dit_key_is_refused_naming_the_index_and_the_key(composed_tiny):
    cfg, root, _ = composed_tiny
    index = _drop_key(root / "dit", "blocks.1.ffn.2.weight")
    with pytest.raises(CheckpointError, match=r"index\.json: missing key 'blocks\.1\.ffn\.2\.weight'") as err:
        ComposedSource(cfg, dit=root / "dit", planner=root / "planner.safetensors", adapter=root / "adapter")
    assert str(index) in str(err.value)


def test_unexpected_planner_key_and_bad_shapes_are_refused(composed_tiny):
    cfg, root, _ = composed_tiny
    with safe_open(str(root / "planner.safetensors"), "pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    save_file({**tensors, "heads.7.extra": torch.zeros(2)}, str(root / "extra.safetensors"))
    with pytest.raises(CheckpointError, match=r"extra\.safetensors: unexpected key 'heads\.7\.extra'"):
        ComposedSource(cfg, dit=root / "dit", planner=root / "extra.safetensors")
    key = "heads.0.proj.weight" if "heads.0.proj.weight" in tensors else sorted(tensors)[0]
    save_file({**tensors, key: torch.zeros(3, 3)}, str(root / "shape.safetensors"))
    with pytest.raises(CheckpointError, match=r"shape\.safetensors: tensor '.*' has shape \[3, 3\]"):
        ComposedSource(cfg, dit=root / "dit", planner=root / "shape.safetensors")


def test_adapter_refusals_name_file_and_field(composed_tiny):
    cfg, root, _ = composed_tiny
    kwargs = {"dit": root / "dit", "planner": root / "planner.safetensors", "adapter": root / "adapter"}
    config_path = root / "adapter" / "adapter_config.json"
    original = json.loads(config_path.read_text())
    for change, pattern in (({"use_dora": True}, "use_dora"), ({"target_modules": ["q", "nope"]}, "'nope' matches no"),
                            ({"bias": "all"}, "bias"), ({"r": 0}, "r must be"),
                            ({"target_modules": ".*q"}, "regex string")):
        config_path.write_text(json.dumps({**original, **change}))
        with pytest.raises(CheckpointError, match=pattern) as err:
            ComposedSource(cfg, **kwargs)
        assert "adapter_config.json" in str(err.value)
    config_path.write_text(json.dumps(original))
    weights = root / "adapter" / "adapter_model.safetensors"
    with safe_open(str(weights), "pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    gone = "base_model.model.blocks.0.cross_attn.v.lora_B.weight"
    save_file({k: v for k, v in tensors.items() if k != gone}, str(weights))
    with pytest.raises(CheckpointError, match=rf"adapter_model\.safetensors: missing key '{gone}'"):
        ComposedSource(cfg, **kwargs)


def test_cli_refuses_a_bad_piece_with_one_line_and_exit_2(composed_tiny, tmp_path):
    cfg, root, _ = composed_tiny
    _drop_key(root / "dit", "blocks.0.self_attn.q.bias")
    (tmp_path / "cfg.json").write_text(cfg.to_json())
    proc = subprocess.run([sys.executable, "-m", "awam", "export", "--dit", str(root / "dit"), "--planner",
                           str(root / "planner.safetensors"), "--adapter", str(root / "adapter"), "--model-config",
                           str(tmp_path / "cfg.json"), "--out", str(tmp_path / "B")], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "missing key 'blocks.0.self_attn.q.bias'" in lines[0] and INDEX_NAME in lines[0]
    assert not (tmp_path / "B" / "graphs").exists()  # refused before any graph was traced


def real_width_two_blocks():
    """The real DiT widths, 2 blocks, exits (1, 2), a 64x64 camera (12 video tokens), small head and scorer."""
    return wan22_real_width(num_layers=2, exits=(1, 2), width=64, height=64, name="real-width-2-blocks",
                            head=HeadConfig(width=64, num_layers=2, num_heads=4, mlp_hidden=128, dit_output_dim=64),
                            scorer=ScorerConfig(width=56, height=56, embed_dim=48, depth=1, num_heads=2, native_grid=4,
                                                traj_hidden=32, head_hidden=32))


@pytest.mark.slow
def test_streaming_export_of_real_width_two_blocks_matches_pytorch(tmp_path):
    """bf16 shards + LoRA -> streaming fp32 export with external data -> runtime replays the streamed PyTorch
    fixtures (every graph, trace and full plans); and the merged weights in the graph are W + scale B A."""
    from export.streaming import write_streaming_bundle
    from runtime.fixtures_check import check_bundle_fixtures

    cfg = real_width_two_blocks()
    paths = write_random_composed(cfg, 0, tmp_path / "ck", lora_rank=4, max_shard_bytes=400 * 2**20)
    assert len(list((tmp_path / "ck" / "dit").glob("diffusion_pytorch_model-0000?-of-0000?.safetensors"))) >= 2
    source = ComposedSource(cfg, **paths)
    summary = write_streaming_bundle(source, tmp_path / "B", source_string="test", dtype="fp32",
                                     external_threshold_bytes=256 * 2**20, progress_stream=None)
    segment = {r.name: r for r in summary.graphs}["segment_0_1"]
    # one real-width block (163,656,704 values) stored as initializers, up to the exporter folding a few
    # vector-sized parameters into Constant nodes and adding the RoPE tables
    assert abs(segment.parameters - 163_656_704) < 1e-3 * 163_656_704
    assert (tmp_path / "B" / "graphs" / "segment_0_1.onnx.data").is_file()
    report = check_bundle_fixtures(str(tmp_path / "B"), trust={"allow_unsigned": True})
    assert report["ok"], report
    assert {r["graph"] for r in report["graphs"]} >= {"segment_0_1", "segment_1_2", "head_1", "head_2"}
    assert [p["mode"] for p in report["plans"]] == ["trace", "full"]

    import onnx
    graph = onnx.load(str(tmp_path / "B" / "graphs" / "segment_1_2.onnx"))
    weights = [onnx.numpy_helper.to_array(t) for t in graph.graph.initializer if tuple(t.dims) == (3072, 3072)]
    base = source.dit.get("blocks.1.cross_attn.v.weight").float()
    merged = (base + source.adapter.delta("blocks.1.cross_attn.v")).numpy()
    assert any(np.allclose(w.T, merged, atol=1e-6) or np.allclose(w, merged, atol=1e-6) for w in weights)
    assert not any(np.allclose(w.T, base.numpy(), atol=1e-6) for w in weights)


def test_fp16_export_keeps_softmax_norms_and_io_in_fp32_and_replays_its_fixtures(tmp_path):
    """--dtype fp16: the DiT Linears are fp16 initializers, every Softmax and LayerNormalization/ReduceMean
    works on fp32 values, graph IO stays fp32, and the runtime replays the fp16 PyTorch fixtures within
    the fp16 tolerances (tiny widths, 2 blocks)."""
    import onnx

    from export.precision import TOLERANCES_FP16
    from export.streaming import write_streaming_bundle
    from runtime.fixtures_check import check_bundle_fixtures

    cfg = two_block_tiny()
    cfg = dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, num_layers=1))
    paths = write_random_composed(cfg, 0, tmp_path / "ck", lora_rank=4)
    write_streaming_bundle(ComposedSource(cfg, **paths), tmp_path / "B", source_string="test", dtype="fp16",
                           progress_stream=None)
    manifest = json.loads((tmp_path / "B" / "manifest.json").read_text())
    assert manifest["model"]["dtype"] == "fp16"
    assert manifest["graphs"]["segment_0_1"]["tolerance"] == TOLERANCES_FP16["segment"]
    assert all(t["dtype"] in ("float32", "int64") for g in manifest["graphs"].values()
               for t in g["inputs"] + g["outputs"])
    model = onnx.shape_inference.infer_shapes(onnx.load(str(tmp_path / "B" / "graphs" / "segment_0_1.onnx")))
    types = {v.name: v.type.tensor_type.elem_type for v in [*model.graph.value_info, *model.graph.input]}
    types.update({t.name: t.data_type for t in model.graph.initializer})
    big = [t for t in model.graph.initializer if len(t.dims) == 2 and min(t.dims) >= cfg.backbone.dim]
    assert big and all(t.data_type == onnx.TensorProto.FLOAT16 for t in big)
    for node in model.graph.node:
        if node.op_type in ("Softmax", "ReduceMean", "LayerNormalization", "Pow", "Sqrt"):
            assert types.get(node.input[0]) == onnx.TensorProto.FLOAT, (node.op_type, node.name)
    report = check_bundle_fixtures(str(tmp_path / "B"), trust={"allow_unsigned": True})
    assert report["ok"], report


def tiny_with_wan_vae():
    """Two tiny blocks behind a reduced Wan2.2 VAE (z 16) and an external (table) text path."""
    from models.config import ImageEncoderConfig, TextConfig

    cfg = two_block_tiny()
    return dataclasses.replace(cfg, image_encoder=ImageEncoderConfig(kind="wan2.2-vae", z_dim=16,
                                                                     channels=(8, 16, 32, 32), decoder_dim=12),
                               text=TextConfig(kind="umt5-xxl", n_tokens=16))


def test_vae_pth_is_checked_by_key_and_exports_with_a_precomputed_text_table(tmp_path):
    """The Wan2.2 VAE piece (official .pth layout, weights_only + mmap) and the caption table file: a
    composed model with both exports streaming, and a VAE file missing a key is refused naming it."""
    from export.streaming import write_streaming_bundle
    from export.text_table import load_table_file
    from runtime.fixtures_check import check_bundle_fixtures

    cfg = tiny_with_wan_vae()
    cfg = dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, num_layers=1))
    paths = write_random_composed(cfg, 0, tmp_path / "ck", lora_rank=4)
    assert set(paths) == {"dit", "adapter", "planner", "vae", "text_table"}
    table = load_table_file(paths.pop("text_table"))
    source = ComposedSource(cfg, **paths)
    write_streaming_bundle(source, tmp_path / "B", source_string="test", text_table=table, progress_stream=None)
    report = check_bundle_fixtures(str(tmp_path / "B"), trust={"allow_unsigned": True})
    assert report["ok"], report

    state = torch.load(paths["vae"], weights_only=True)
    gone = sorted(state)[3]
    torch.save({k: v for k, v in state.items() if k != gone}, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError, match=rf"bad\.pth: missing key '{gone}'"):
        ComposedSource(cfg, **{**paths, "vae": tmp_path / "bad.pth"})
    torch.save({"weights": [1, 2]}, tmp_path / "odd.pth")
    with pytest.raises(CheckpointError, match=r"odd\.pth: expected a flat state dict"):
        ComposedSource(cfg, **{**paths, "vae": tmp_path / "odd.pth"})
