"""umT5-XXL port (models/umt5.py) and the umT5 caption table (export/umt5_table.py): relative position
buckets against a hand computation, the official key table on the meta device, a sentencepiece tokenizer
trained here, trimmed per-caption encoding equal to Wan's padded + masked run, loading by name."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from export.text_table import check_table
from export.umt5_table import umt5_caption_table
from models.config import tiny
from models.umt5 import UMT5_XXL, UMT5Config, UMT5Encoder, UMT5Tokenizer, load_official_t5, relative_position_bucket
from runtime.text import all_captions

pytestmark = pytest.mark.usefixtures("torch_one_thread")

# key - query -> bucket for 32 bidirectional buckets, max distance 128, worked by hand:
# 16 buckets per sign (positive distances add 16), |d| < 8 exact, else 8 + floor(ln(|d|/8) / ln(16) * 8), <= 15.
HAND = {0: 0, -1: 1, -7: 7, 7: 16 + 7, 1: 17,
        -8: 8,            # ln(1) = 0
        -12: 9,           # 8 * ln(1.5) / ln(16) = 1.17
        20: 16 + 10,      # 8 * ln(2.5) / ln(16) = 2.64
        -32: 12,          # 8 * ln(4) / ln(16) = 4 exactly
        -64: 14,          # 8 * ln(8) / ln(16) = 6
        -127: 15,         # 7.98
        128: 16 + 15,     # 8 -> capped at 15
        -1000: 15, 511: 31}


def test_relative_position_buckets_match_a_hand_computation():
    rel = torch.tensor(list(HAND), dtype=torch.long)
    assert relative_position_bucket(rel).tolist() == list(HAND.values())


def test_relative_bias_of_a_layer_uses_key_minus_query():
    cfg = UMT5Config(vocab=10, dim=8, dim_attn=8, dim_ffn=16, num_heads=2, num_layers=1)
    layer = UMT5Encoder(cfg).blocks[0].pos_embedding
    bias = layer(3, 5)
    assert bias.shape == (1, 2, 3, 5)
    weight = layer.embedding.weight
    assert torch.equal(bias[0, :, 2, 0], weight[relative_position_bucket(torch.tensor(-2))])
    assert torch.equal(bias[0, :, 0, 4], weight[relative_position_bucket(torch.tensor(4))])


def test_umt5_xxl_key_table_on_meta():
    with torch.device("meta"):
        model = UMT5Encoder(UMT5_XXL)
    table = [(k, tuple(v.shape)) for k, v in model.state_dict().items()]
    block = [("norm1.weight", (4096,)), ("attn.q.weight", (4096, 4096)), ("attn.k.weight", (4096, 4096)),
             ("attn.v.weight", (4096, 4096)), ("attn.o.weight", (4096, 4096)), ("norm2.weight", (4096,)),
             ("ffn.gate.0.weight", (10240, 4096)), ("ffn.fc1.weight", (10240, 4096)),
             ("ffn.fc2.weight", (4096, 10240)), ("pos_embedding.embedding.weight", (32, 64))]
    expected = [("token_embedding.weight", (256384, 4096))]
    expected += [(f"blocks.{i}.{k}", s) for i in range(24) for k, s in block]
    expected += [("norm.weight", (4096,))]
    assert table == expected
    assert sum(p.numel() for p in model.parameters()) == 5_680_910_336


@pytest.fixture(scope="module")
def tokenizer_dir(tmp_path_factory):
    """A small sentencepiece model trained on the captions, saved as a tokenizer directory's spiece.model
    (T5 ids: pad 0, eos 1, unk 2, no bos)."""
    import sentencepiece

    root = tmp_path_factory.mktemp("umt5_tokenizer")
    sentences = all_captions() + ["the quick brown fox", "a car drives on the road"]
    sentencepiece.SentencePieceTrainer.train(
        sentence_iterator=iter(sentences), model_prefix=str(root / "spiece"), vocab_size=160,
        model_type="unigram", pad_id=0, eos_id=1, unk_id=2, bos_id=-1, minloglevel=2, hard_vocab_limit=False)
    return root


@pytest.fixture(scope="module")
def small_encoder():
    torch.manual_seed(0)
    cfg = UMT5Config(vocab=160, dim=64, dim_attn=64, dim_ffn=96, num_heads=4, num_layers=2)
    model = UMT5Encoder(cfg).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(std=0.3)
    return model


def test_tokenizer_appends_eos_and_truncates(tokenizer_dir):
    tok = UMT5Tokenizer(tokenizer_dir)
    ids = tok("Vehicle  cruising at 5.0 m/s in urban environment. ")
    assert ids[-1] == 1 and 1 not in ids[:-1] and 0 not in ids and len(ids) > 5
    assert ids == tok("Vehicle cruising at 5.0 m/s in urban environment.")  # whitespace cleaning
    assert len(tok("Vehicle " * 600, max_length=512)) == 512
    with pytest.raises(ValueError, match="ASCII"):
        tok("Véhicule")
    with pytest.raises(FileNotFoundError, match="spiece.model"):
        UMT5Tokenizer(tokenizer_dir / "missing")


def test_trimmed_encoding_equals_the_padded_masked_run(small_encoder, tokenizer_dir):
    tok = UMT5Tokenizer(tokenizer_dir)
    captions = ["Vehicle fast turning left at 12.3 m/s in urban environment.",
                "Vehicle stationary at 0.0 m/s in urban environment."]
    ids = [tok(c) for c in captions]
    trimmed = small_encoder.encode_captions(ids)
    seq = 64  # Wan pads to 512 with a mask; any padded length shows the same
    padded = torch.zeros(2, seq, dtype=torch.long)
    mask = torch.zeros(2, seq, dtype=torch.long)
    for i, row in enumerate(ids):
        padded[i, :len(row)] = torch.tensor(row)
        mask[i, :len(row)] = 1
    with torch.no_grad():
        full = small_encoder(padded, mask)
    for i, row in enumerate(ids):
        assert trimmed[i].shape == (len(row), 64)
        assert torch.allclose(trimmed[i], full[i, :len(row)], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(trimmed[0][:3], trimmed[1][:3])  # the bias makes rows position-aware


@pytest.fixture(scope="module")
def umt5_table(small_encoder, tokenizer_dir):
    """(config, table): tiny's captions through the small umT5 (text_dim 64 = its width, 64 token rows)."""
    cfg = dataclasses.replace(tiny(), text=dataclasses.replace(tiny().text, n_tokens=64))
    return cfg, umt5_caption_table(cfg, small_encoder, UMT5Tokenizer(tokenizer_dir), progress_stream=None)


def test_caption_table_from_umt5_covers_the_config(small_encoder, tokenizer_dir, umt5_table):
    cfg, table = umt5_table
    tok = UMT5Tokenizer(tokenizer_dir)
    assert list(table.captions) == all_captions(cfg.to_dict())
    lengths = [len(tok(c)) for c in table.captions]
    assert table.contexts.shape == (len(table.captions), max(lengths), 64) and max(lengths) < 64
    i = int(np.argmin(lengths))
    assert np.all(table.contexts[i, lengths[i]:] == 0) and np.all(np.abs(table.contexts[i, :lengths[i]]).sum(1) > 0)
    one = small_encoder.encode_captions([tok(table.captions[i])])[0].numpy()
    assert np.array_equal(table.contexts[i, :lengths[i]], one)
    assert table.tokenizer.startswith("umt5-xxl spiece.model sha256 ") and table.encoder == "umt5-xxl"
    checked = check_table(table, cfg, "table")
    assert checked.captions == table.captions and np.array_equal(checked.contexts, table.contexts)
    narrow = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, text_dim=32))
    with pytest.raises(ValueError, match="text_dim"):
        umt5_caption_table(narrow, small_encoder, tok, progress_stream=None)


def test_table_file_round_trip_and_refusals(umt5_table, tmp_path):
    from export.text_table import CaptionTable, TextTableError, load_table_file, save_table_file

    cfg, table = umt5_table
    # a precomputed file may hold more captions, in any order: the bundle keeps the config's, sorted
    extra = CaptionTable(("Vehicle flying.",) + table.captions[::-1],
                         np.concatenate([table.contexts[:1], table.contexts[::-1]]), table.encoder, table.tokenizer)
    loaded = load_table_file(save_table_file(tmp_path / "t.npz", extra))
    assert loaded.captions == extra.captions and loaded.tokenizer == table.tokenizer
    checked = check_table(loaded, cfg, "t.npz")
    assert checked.captions == table.captions and np.array_equal(checked.contexts, table.contexts)
    short = CaptionTable(table.captions[1:], table.contexts[1:], table.encoder, table.tokenizer)
    with pytest.raises(TextTableError, match=r"t.npz: 1 of the 1212 captions .* missing, first 'Vehicle cruising"):
        check_table(load_table_file(save_table_file(tmp_path / "t.npz", short)), cfg, "t.npz")
    np.savez(tmp_path / "bad.npz", captions=np.array(["a"]))
    with pytest.raises(TextTableError, match="bad.npz: missing array 'contexts'"):
        load_table_file(tmp_path / "bad.npz")


def test_loads_the_checkpoint_by_name_in_bf16(small_encoder, tmp_path):
    path = tmp_path / "models_t5_umt5-xxl-enc-bf16.pth"
    torch.save({k: v.to(torch.bfloat16) for k, v in small_encoder.state_dict().items()}, path)
    loaded = load_official_t5(path, small_encoder.cfg)
    assert loaded.token_embedding.weight.dtype == torch.bfloat16
    assert all(torch.equal(a, b.to(torch.bfloat16)) for a, b in
               zip(loaded.state_dict().values(), small_encoder.state_dict().values()))
    out = loaded.encode_captions([[5, 6, 7, 1]])[0]
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    as_fp32 = load_official_t5(path, small_encoder.cfg, dtype=torch.float32)
    assert as_fp32.norm.weight.dtype == torch.float32

    state = {k: v for k, v in small_encoder.state_dict().items() if k != "norm.weight"}
    state["encoder.norm.weight"] = torch.ones(64)
    torch.save(state, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match=r"bad.pth.*norm.weight.*encoder.norm.weight"):
        load_official_t5(tmp_path / "bad.pth", small_encoder.cfg)


def test_text_table_command_refuses_a_missing_tokenizer_in_one_line(tmp_path):
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-m", "awam", "text-table", "--t5", str(tmp_path / "t5.pth"),
                             "--tokenizer", str(tmp_path / "nope"), "--out", str(tmp_path / "t.npz")],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.startswith("awam text-table: ") and "spiece.model" in result.stderr
    assert not (tmp_path / "t.npz").exists()
