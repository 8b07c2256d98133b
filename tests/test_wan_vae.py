"""Wan2.2 VAE port (models/wan_vae.py): official key tables on the meta device, the single-image 2-D
reduction against the 3-D causal modules (fp64), the exported 2-D graph against PyTorch, latent statistics,
loading a state-dict file by name.

tests/data/wan22_vae_state_dict.tsv is the team's reference table (encoder.* and conv1.*);
tests/data/wan22_vae_full_state_dict.tsv adds conv2.* and decoder.*: it was written by building the
official `WanVAE_` of Wan-Video/Wan2.2 wan/modules/vae2_2.py (dim 160, dec_dim 256, z 48, temperal_downsample
[False, True, True]) on the meta device and walking its state_dict(); its totals equal the reference's
'# group' lines."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from models.config import ImageEncoderConfig, wan22_ti2v_5b
from models.wan_vae import STATS_PATH, Wan22VAE, load_official_vae
from tests.reference import reference_table

pytestmark = pytest.mark.usefixtures("torch_one_thread")

SMALL = ImageEncoderConfig(kind="wan2.2-vae", z_dim=4, channels=(8, 16, 32, 32), decoder_dim=12)
"""Same topology as TI2V-5B (4 stages, two with temporal AvgDown, attention in the middle), width 8."""


class _NotATensor:
    """An arbitrary pickled object: torch.load(weights_only=True) must refuse it."""


def _rows(name: str) -> list[tuple[str, str, str]]:
    lines = reference_table(name).read_text().splitlines()[1:]
    return [tuple(line.split("\t")) for line in lines if line.strip() and not line.startswith("#")]


def _table(module) -> list[tuple[str, str, str]]:
    return [(k, "x".join(str(n) for n in v.shape), str(v.numel())) for k, v in module.state_dict().items()]


@pytest.fixture(scope="module")
def real_meta():
    with torch.device("meta"):
        return Wan22VAE(wan22_ti2v_5b().image_encoder)


@pytest.fixture(scope="module")
def small():
    torch.manual_seed(0)
    vae = Wan22VAE(SMALL, torch.randn(4), torch.rand(4) + 0.5).eval()
    with torch.no_grad():  # the official init zeroes attention's proj; random everything so every path counts
        for p in vae.parameters():
            p.copy_(torch.randn_like(p) * 0.3)
    return vae


def test_encoder_and_conv1_keys_equal_the_reference_table(real_meta):
    table = _table(real_meta)
    assert table[:86] == _rows("wan22_vae_state_dict.tsv")
    assert sum(p.numel() for k, p in real_meta.state_dict().items() if k.split(".")[0] in ("encoder", "conv1")) \
        == 149_637_088


def test_whole_vae_keys_equal_the_official_module_table(real_meta):
    table = _table(real_meta)
    assert table == _rows("wan22_vae_full_state_dict.tsv")
    groups = {}
    for key, _, numel in table:
        count, total = groups.get(key.split(".")[0], (0, 0))
        groups[key.split(".")[0]] = (count + 1, total + int(numel))
    # the '# group' lines of the reference table
    assert groups == {"encoder": (84, 149_627_776), "conv1": (2, 9_312), "conv2": (2, 2_352),
                      "decoder": (108, 555_049_228)}
    assert sum(p.numel() for p in real_meta.parameters()) == 704_688_668


def test_single_frame_graph_keeps_only_the_2d_weights(real_meta):
    with torch.device("meta"):
        graph = real_meta.single_frame_encoder()
    stats = 2 * 48  # latent mean and 1/std (constants of the graph)
    log_var_rows = 48 * 96 + 48  # conv1's log_var half, never computed for the deterministic encode
    # reference §6.1: 53,878,048 effective 2-D parameters (conv1 whole)
    assert sum(b.numel() for b in graph.buffers()) - stats == 53_878_048 - log_var_rows


def test_latent_statistics_come_from_the_json_and_are_not_in_the_state_dict(real_meta):
    data = json.loads(STATS_PATH.read_text())
    assert torch.equal(real_meta.latent_mean, torch.tensor(data["mean"], dtype=torch.float32))
    assert torch.equal(real_meta.latent_std, torch.tensor(data["std"], dtype=torch.float32))
    assert torch.equal(real_meta.latent_inv_std, 1.0 / torch.tensor(data["std"], dtype=torch.float32))
    assert not any(k.startswith("latent") for k in real_meta.state_dict())
    assert real_meta.latent_mean[:3].tolist() == pytest.approx([-0.2289, -0.0052, -0.1323])


def test_2d_reduction_equals_the_3d_causal_module_on_one_frame_fp64(small):
    vae = Wan22VAE(SMALL, small.latent_mean, small.latent_std).double().eval()  # stats follow the dtype
    vae.load_state_dict({k: v.double() for k, v in small.state_dict().items()})
    gen = torch.Generator().manual_seed(1)
    image = torch.rand(2, 3, 64, 96, generator=gen, dtype=torch.float64) * 2 - 1
    with torch.no_grad():
        causal = vae.encode_causal(image)
        reduced = vae.encode(image)
        graph = vae.single_frame_encoder()(image[:, :, None])
    assert causal.shape == (2, 4, 1, 4, 6)
    assert float(causal.abs().max()) > 0.5
    assert float((reduced - causal).abs().max()) < 1e-12
    assert torch.equal(graph, reduced)


def test_exported_single_frame_graph_matches_pytorch(small, tmp_path):
    import onnx
    import onnxruntime as ort

    from export.onnx_export import export_graph

    module = small.single_frame_encoder().eval()
    image = torch.rand(1, 3, 64, 96, generator=torch.Generator().manual_seed(2)) * 2 - 1
    exported = export_graph(module, {"image": image}, ["latent"], tmp_path / "image_encoder.onnx")
    proto = onnx.load(str(exported.path))
    stored = sum(int(np.prod(t.dims)) for t in proto.graph.initializer)
    assert stored <= sum(b.numel() for b in module.buffers())  # no time_conv, no log_var rows, no decoder
    assert max(len(t.dims) for t in proto.graph.initializer) == 4  # 2-D kernels only, no [O, I, 3, 3, 3]
    session = ort.InferenceSession(str(exported.path), providers=["CPUExecutionProvider"])
    (latent,) = session.run(["latent"], {"image": image.numpy()})
    with torch.no_grad():
        expected = small.encode_causal(image).numpy()
    assert latent.shape == expected.shape
    assert np.abs(latent - expected).max() < 1e-4 * max(1.0, np.abs(expected).max())


def test_decode_inverts_the_normalisation_and_has_the_image_shape(small):
    latent = torch.randn(1, 4, 1, 4, 6, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        rgb = small.decode(latent)
        raw = Wan22VAE(SMALL).eval()
        raw.load_state_dict(small.state_dict())
        unnormalised = latent * small.latent_std.view(1, -1, 1, 1, 1) + small.latent_mean.view(1, -1, 1, 1, 1)
        again = raw.decode(unnormalised)
    assert rgb.shape == (1, 3, 1, 64, 96)
    assert torch.allclose(rgb, again, atol=1e-5)
    with pytest.raises(ValueError, match="latent"):
        small.decode(torch.zeros(1, 4, 2, 4, 6))
    with pytest.raises(ValueError, match="multiples of 16"):
        small.encode(torch.zeros(1, 3, 40, 96))


def test_loads_a_state_dict_file_by_name_and_refuses_wrong_keys(small, tmp_path):
    path = tmp_path / "Wan2.2_VAE.pth"
    torch.save({k: v.to(torch.bfloat16) for k, v in small.state_dict().items()}, path)
    fresh = Wan22VAE(SMALL, small.latent_mean, small.latent_std).eval()
    load_official_vae(fresh, path)
    assert all(torch.equal(a, b.to(torch.bfloat16).float()) for a, b in
               zip(fresh.state_dict().values(), small.state_dict().values()))

    broken = dict(small.state_dict())
    broken["encoder.extra.weight"] = broken.pop("decoder.head.2.bias")
    torch.save(broken, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match=r"bad.pth.*decoder.head.2.bias.*encoder.extra.weight"):
        load_official_vae(fresh, tmp_path / "bad.pth")

    torch.save({"x": _NotATensor()}, tmp_path / "pickle.pth")
    with pytest.raises(Exception, match="(?i)weights_only|unsupported|global"):
        load_official_vae(fresh, tmp_path / "pickle.pth")
