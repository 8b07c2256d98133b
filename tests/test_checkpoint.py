"""Checkpoint format: round trip, and refusal of corrupted or mismatched files (safetensors, no pickle)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from models.awam import AdaptiveWAM
from models.checkpoint import FORMAT, CheckpointError, load_checkpoint, read_header, save_checkpoint
from models.config import tiny


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    torch.manual_seed(3)
    model = AdaptiveWAM(tiny()).eval()
    path = save_checkpoint(model, tmp_path_factory.mktemp("ckpt") / "tiny.safetensors")
    return model, path


def _rewrite(src, dst, edit_tensors=None, metadata=None):
    tensors = load_file(str(src))
    if edit_tensors:
        edit_tensors(tensors)
    if metadata is None:
        cfg, _ = read_header(src)
        metadata = {"format": FORMAT, "version": "1", "config": cfg.to_json()}
    save_file(tensors, str(dst), metadata=metadata)
    return dst


def test_round_trip_restores_config_and_every_weight(saved):
    model, path = saved
    loaded = load_checkpoint(path)
    assert loaded.cfg == model.cfg and not loaded.training
    ref, got = model.state_dict(), loaded.state_dict()
    assert list(ref) == list(got)
    assert all(torch.equal(ref[k], got[k]) for k in ref)
    prefixes = {k.split(".")[0] for k in got}
    assert prefixes == {"backbone", "image_encoder", "text_encoder", "heads", "scorer"}
    assert {k.split(".")[1] for k in got if k.startswith("heads.")} == {str(i) for i in range(6)}
    image = torch.rand(1, 3, 128, 256) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(loaded.encode_image(image), model.encode_image(image), rtol=0, atol=0)


def test_refuses_wrong_format_version_and_config(saved, tmp_path):
    _, path = saved
    cfg_json = read_header(path)[0].to_json()
    cases = {
        "format": {"format": "something-else", "version": "1", "config": cfg_json},
        "version": {"format": FORMAT, "version": "2", "config": cfg_json},
        "invalid config": {"format": FORMAT, "version": "1", "config": "{not json"},
    }
    for message, metadata in cases.items():
        bad = _rewrite(path, tmp_path / f"{message}.safetensors", metadata=metadata)
        with pytest.raises(CheckpointError, match=message) as info:
            load_checkpoint(bad)
        assert str(bad) in str(info.value)
    unknown = json.loads(cfg_json)
    unknown["head"]["colour"] = 3
    bad = _rewrite(path, tmp_path / "unknown.safetensors",
                   metadata={"format": FORMAT, "version": "1", "config": json.dumps(unknown)})
    with pytest.raises(CheckpointError, match="colour"):
        load_checkpoint(bad)


def test_refuses_missing_unexpected_shape_dtype_and_non_finite(saved, tmp_path):
    _, path = saved
    key = "heads.2.proj.weight"

    def drop(t):
        del t[key]

    def extra(t):
        t["heads.6.proj.weight"] = torch.zeros(2, 2)

    def reshape(t):
        t[key] = t[key][:, :-1].contiguous()

    def half(t):
        t[key] = t[key].half()

    def nan(t):
        t[key] = t[key].clone()
        t[key][0, 0] = float("nan")

    cases = [(drop, "missing tensor.*heads.2.proj.weight"), (extra, "unexpected tensor.*heads.6.proj.weight"),
             (reshape, "heads.2.proj.weight' has shape"), (half, "dtype F16, expected F32"),
             (nan, "non-finite.*heads.2.proj.weight")]
    for edit, message in cases:
        bad = _rewrite(path, tmp_path / f"{edit.__name__}.safetensors", edit_tensors=edit)
        with pytest.raises(CheckpointError, match=message):
            load_checkpoint(bad)


def test_refuses_truncated_garbage_and_absent_files(saved, tmp_path):
    _, path = saved
    data = path.read_bytes()
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(data[: len(data) // 2])
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(np.random.default_rng(0).bytes(4096))
    pickled = tmp_path / "pickled.safetensors"
    torch.save({"x": torch.zeros(2)}, pickled)
    for bad in (truncated, garbage, pickled):
        with pytest.raises(CheckpointError, match="not a readable safetensors file|cannot read") as info:
            load_checkpoint(bad)
        assert bad.name in str(info.value)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "absent.safetensors")


def test_rebase_carries_everything_but_the_heads_onto_another_presets_base(tmp_path):
    """`awam train --stage heads --preset tiny-road --init WORLD`: the world model's tensors come over bit for
    bit, the heads are the new base's random init, and the result saves as an overlay of the new base."""
    from models.checkpoint import (overlay_base, random_init_model, rebase_checkpoint, save_overlay_checkpoint)
    world = random_init_model("tiny", 0)
    state = world.state_dict()
    trained = ["backbone.blocks.3.self_attn.q.weight"] + [k for k in state if k.startswith("heads.0.")][:2]
    with torch.no_grad():
        for key in trained:  # a trained backbone tensor, and trained heads that must not come over
            state[key].add_(0.5)
    path = save_overlay_checkpoint(world, "random-init:tiny:0", trained, tmp_path / "world.safetensors")
    assert overlay_base(path, "random-init:tiny:0") == "random-init:tiny:0"

    model, base, carried = rebase_checkpoint(path, "tiny-road")
    assert base == "random-init:tiny-road:0" and model.cfg.name == "tiny-road"
    assert model.cfg.head.target == "road-mlp-residual" and model.cfg.head.start_noise_scale == 0.25
    assert carried == ["backbone.blocks.3.self_attn.q.weight"]  # heads.* are never carried
    assert torch.equal(model.state_dict()[carried[0]], world.state_dict()[carried[0]])
    fresh = random_init_model("tiny-road", 0).state_dict()
    assert all(torch.equal(v, fresh[k]) for k, v in model.state_dict().items() if k.startswith("heads."))
    out = save_overlay_checkpoint(model, base, carried, tmp_path / "road.safetensors")
    assert overlay_base(out, "random-init:tiny:0") == base
    again = load_checkpoint(out)
    assert again.cfg == model.cfg and torch.equal(again.state_dict()[carried[0]], model.state_dict()[carried[0]])


def test_rebase_refuses_a_preset_that_differs_beyond_the_head_and_an_unknown_one(saved, tmp_path):
    from models.checkpoint import rebase_checkpoint
    _, path = saved
    with pytest.raises(CheckpointError, match="differs from the checkpoint's config .* in backbone, camera"):
        rebase_checkpoint(path, "wan2.2-ti2v-5b")  # refused from the configs alone: nothing 5B is built
    with pytest.raises(CheckpointError, match="unknown preset 'tiny-rod'"):
        rebase_checkpoint(path, "tiny-rod")
