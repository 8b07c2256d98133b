"""Sharded safetensors checkpoints in the official Wan2.2 layout: round trip and refusal of hostile input."""
from __future__ import annotations

import dataclasses
import json
import os

import pytest
import torch
from safetensors.torch import save_file

from models.backbone import WanBackbone
from models.config import tiny
from models.safetensors_loader import (INDEX_NAME, CheckpointError, load_into, load_sharded_state_dict,
                                       save_sharded_state_dict)


def small_backbone():
    torch.manual_seed(0)
    return WanBackbone(dataclasses.replace(tiny().backbone, num_layers=2))


def write_index(directory, weight_map, **extra):
    (directory / INDEX_NAME).write_text(json.dumps({"weight_map": weight_map, **extra}))


def test_tiny_preset_round_trip_through_two_shards(tmp_path):
    torch.manual_seed(0)
    model = WanBackbone(tiny().backbone)
    total = sum(t.numel() * t.element_size() for t in model.state_dict().values())
    names = save_sharded_state_dict(model.state_dict(), tmp_path, max_shard_bytes=total * 6 // 10)
    assert len(names) == 2 and all((tmp_path / n).is_file() for n in names)
    index = json.loads((tmp_path / INDEX_NAME).read_text())
    assert index["metadata"]["total_size"] == total and set(index["weight_map"].values()) == set(names)
    state = load_sharded_state_dict(tmp_path)
    torch.manual_seed(1)
    other = WanBackbone(tiny().backbone)
    load_into(other, state, source=str(tmp_path))
    assert all(torch.equal(a, b) for a, b in zip(other.state_dict().values(), model.state_dict().values()))


def test_meta_built_module_takes_tensors_with_assign(tmp_path):
    save_sharded_state_dict(small_backbone().state_dict(), tmp_path, max_shard_bytes=10**9)
    with torch.device("meta"):
        meta = WanBackbone(dataclasses.replace(tiny().backbone, num_layers=2))
    load_into(meta, load_sharded_state_dict(tmp_path), assign=True)
    assert meta.patch_embedding.weight.device.type == "cpu"


@pytest.fixture
def checkpoint(tmp_path):
    """Two valid shards a.safetensors / b.safetensors and their weight map."""
    state = small_backbone().state_dict()
    keys = list(state)
    half = len(keys) // 2
    save_file({k: state[k].contiguous() for k in keys[:half]}, str(tmp_path / "a.safetensors"))
    save_file({k: state[k].contiguous() for k in keys[half:]}, str(tmp_path / "b.safetensors"))
    weight_map = {k: "a.safetensors" for k in keys[:half]} | {k: "b.safetensors" for k in keys[half:]}
    write_index(tmp_path, weight_map)
    assert len(load_sharded_state_dict(tmp_path)) == len(keys)
    return tmp_path, weight_map, state


@pytest.mark.parametrize("shard, message", [
    ("../a.safetensors", "leaves the checkpoint directory"),
    ("/etc/passwd", "leaves the checkpoint directory"),
    ("sub\\a.safetensors", "not a plain file name"),
    ("missing.safetensors", "does not exist"),
])
def test_refuses_shard_paths_outside_or_missing(checkpoint, shard, message):
    directory, weight_map, _ = checkpoint
    key = next(iter(weight_map))
    write_index(directory, weight_map | {key: shard})
    with pytest.raises(CheckpointError, match=message):
        load_sharded_state_dict(directory)


def test_refuses_symlinked_shard_leaving_the_directory(checkpoint, tmp_path_factory):
    directory, weight_map, _ = checkpoint
    outside = tmp_path_factory.mktemp("outside") / "x.safetensors"
    os.replace(directory / "b.safetensors", outside)
    os.symlink(outside, directory / "b.safetensors")
    with pytest.raises(CheckpointError, match="resolves outside"):
        load_sharded_state_dict(directory)


def test_refuses_inconsistent_key_sets(checkpoint):
    directory, weight_map, state = checkpoint
    write_index(directory, weight_map | {"blocks.0.extra": "a.safetensors"})
    with pytest.raises(CheckpointError, match="lacks 1 key"):
        load_sharded_state_dict(directory)
    smaller = dict(weight_map)
    del smaller["head.head.bias"]
    write_index(directory, smaller)
    with pytest.raises(CheckpointError, match="does not assign"):
        load_sharded_state_dict(directory)
    # the same key stored in both shards: the index can assign it to only one of them
    key_in_b = next(k for k, v in weight_map.items() if v == "b.safetensors")
    a_keys = [k for k, v in weight_map.items() if v == "a.safetensors"]
    save_file({k: state[k].contiguous() for k in a_keys + [key_in_b]}, str(directory / "a.safetensors"))
    write_index(directory, weight_map)
    with pytest.raises(CheckpointError, match=r"a\.safetensors: holds 1 key"):
        load_sharded_state_dict(directory)


@pytest.mark.parametrize("text, message", [
    ("{not json", "not valid JSON"),
    ("[]", "'weight_map' object"),
    ('{"weight_map": {}}', "empty"),
    ('{"weight_map": {"a": 3}}', "not a file name"),
    ('{"weight_map": {"a": "a.safetensors"}, "extra": 1}', "unknown top-level"),
    ('{"weight_map": {"a": "a.safetensors"}, "metadata": {"total_size": -1}}', "total_size"),
])
def test_refuses_malformed_index(checkpoint, text, message):
    directory, _, _ = checkpoint
    (directory / INDEX_NAME).write_text(text)
    with pytest.raises(CheckpointError, match=message):
        load_sharded_state_dict(directory)


def test_refuses_wrong_total_size_bad_dtype_and_corrupt_shard(checkpoint):
    directory, weight_map, state = checkpoint
    write_index(directory, weight_map, metadata={"total_size": 12})
    with pytest.raises(CheckpointError, match="total_size 12"):
        load_sharded_state_dict(directory)
    write_index(directory, weight_map)
    b_keys = [k for k, v in weight_map.items() if v == "b.safetensors"]
    tensors = {k: state[k].contiguous() for k in b_keys}
    tensors[b_keys[0]] = tensors[b_keys[0]].to(torch.int64)
    save_file(tensors, str(directory / "b.safetensors"))
    with pytest.raises(CheckpointError, match="dtype torch.int64"):
        load_sharded_state_dict(directory)
    (directory / "b.safetensors").write_bytes((directory / "a.safetensors").read_bytes()[:100])
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_sharded_state_dict(directory)


def test_load_into_lists_missing_unexpected_and_mismatched_keys():
    model = small_backbone()
    state = dict(model.state_dict())
    del state["head.head.bias"]
    state["blocks.9.modulation"] = torch.zeros(1)
    state["blocks.0.modulation"] = torch.zeros(1, 6, 7)
    with pytest.raises(CheckpointError) as caught:
        load_into(model, state, source="ckpt-dir")
    text = str(caught.value)
    assert "ckpt-dir" in text and "1 missing" in text and "head.head.bias" in text
    assert "1 unexpected" in text and "blocks.9.modulation" in text
    assert "shape mismatch" in text and "(1, 6, 7) in ckpt-dir, (1, 6, 128) in model" in text


def test_missing_directory_or_files(tmp_path):
    with pytest.raises(CheckpointError, match="not a directory"):
        load_sharded_state_dict(tmp_path / "nope")
    with pytest.raises(CheckpointError, match="neither"):
        load_sharded_state_dict(tmp_path)
