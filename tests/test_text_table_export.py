"""A preset whose text encoder is external (kind 'umt5-xxl', so the model has none): the caption table
comes from umT5 (models/umt5.py, small random weights, a sentencepiece model trained here), the bundle
carries it, the torch-free runtime plans with it, and both `awam verify` paths pass. This is the real
preset's text path at a size that exports in seconds (2 blocks, one exit)."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from export.bundle_writer import write_bundle
from export.umt5_table import umt5_caption_table
from export.verify import verify_bundle
from models.awam import AdaptiveWAM
from models.config import TextConfig, tiny
from models.umt5 import UMT5Config, UMT5Encoder, UMT5Tokenizer
from runtime.bundle import load_bundle
from runtime.fixtures_check import check_bundle_fixtures
from runtime.text import all_captions

pytestmark = [pytest.mark.usefixtures("torch_one_thread"), pytest.mark.slow]


def test_external_encoder_table_exports_plans_and_verifies(tmp_path):
    import sentencepiece

    sentencepiece.SentencePieceTrainer.train(
        sentence_iterator=iter(all_captions()), model_prefix=str(tmp_path / "spiece"), vocab_size=120,
        model_type="unigram", pad_id=0, eos_id=1, unk_id=2, bos_id=-1, minloglevel=2, hard_vocab_limit=False)
    base = tiny()
    cfg = dataclasses.replace(base, name="tiny-umt5", exits=(2,),
                              backbone=dataclasses.replace(base.backbone, num_layers=2, text_len=64),
                              text=TextConfig(kind="umt5-xxl", n_tokens=64))
    torch.manual_seed(0)
    model = AdaptiveWAM(cfg).eval()
    assert model.text_encoder is None
    encoder = UMT5Encoder(UMT5Config(vocab=120, dim=64, dim_attn=64, dim_ffn=96, num_heads=4, num_layers=2)).eval()
    table = umt5_caption_table(cfg, encoder, UMT5Tokenizer(tmp_path), progress_stream=None)

    with pytest.raises(ValueError, match="external text encoder"):
        write_bundle(model, tmp_path / "none", source="test", fixture_frames=0, progress_stream=None)
    write_bundle(model, tmp_path / "B", source="test", fixture_frames=1, progress_stream=None, text_table=table)
    bundle = load_bundle(tmp_path / "B", allow_unsigned=True)
    assert "text_encoder" not in bundle.graphs and bundle.text.contexts.shape == table.contexts.shape
    assert bundle.manifest["text"]["encoder"] == "umt5-xxl"

    fixtures = check_bundle_fixtures(str(tmp_path / "B"), trust={"allow_unsigned": True})
    assert fixtures["ok"], fixtures
    report = verify_bundle(tmp_path / "B", model, "test", seeds=1, trust={"allow_unsigned": True})
    assert report["ok"], [r for r in report["graphs"] + report["plans"] if not r["ok"]]
    assert not any(r["graph"] == "text_contexts" for r in report["graphs"])  # nothing live to compare with
