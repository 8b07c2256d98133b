"""Single-frame image encoder: Wan2.2-VAE-like interface, normalisation parameters, decoder, factory."""
from __future__ import annotations

import pytest
import torch

from models.config import tiny, wan22_ti2v_5b
from models.image_encoder import TinyImageEncoder, build_image_encoder


@pytest.fixture(scope="module")
def encoder():
    torch.manual_seed(0)
    return build_image_encoder(tiny()).eval()


def test_encode_decode_shapes(encoder):
    cfg = tiny()
    image = torch.rand(2, 3, cfg.camera.height, cfg.camera.width) * 2 - 1
    with torch.no_grad():
        latent = encoder.encode(image)
        again = encoder(image[:, :, None])  # [B, 3, 1, H, W] as the VAE takes a one-frame video
        rgb = encoder.decode(latent)
    h, w = cfg.camera.latent_hw
    assert isinstance(encoder, TinyImageEncoder)
    assert latent.shape == (2, cfg.image_encoder.z_dim, 1, h, w) and latent.dtype == torch.float32
    assert torch.equal(latent, again)
    assert rgb.shape == (2, 3, 1, cfg.camera.height, cfg.camera.width)


def test_latent_normalisation_uses_the_per_channel_parameters(encoder):
    cfg = tiny()
    image = torch.rand(1, 3, 64, 96) * 2 - 1
    mean = torch.linspace(-1, 1, cfg.image_encoder.z_dim)
    std = torch.linspace(0.5, 2, cfg.image_encoder.z_dim)
    with torch.no_grad():
        raw = encoder.encode(image)
        encoder.latent_mean.copy_(mean)
        encoder.latent_std.copy_(std)
        normalised = encoder.encode(image)
        decoded_norm = encoder.decode(normalised)
        encoder.latent_mean.zero_()
        encoder.latent_std.fill_(1)
        decoded_raw = encoder.decode(raw)
    assert torch.allclose(normalised, (raw - mean[None, :, None, None, None]) / std[None, :, None, None, None],
                          atol=1e-6)
    assert torch.allclose(decoded_norm, decoded_raw, atol=1e-5)  # decode inverts the normalisation
    keys = set(encoder.state_dict())
    assert {"latent_mean", "latent_std"} <= keys
    assert not encoder.latent_mean.requires_grad


def test_refuses_bad_shapes(encoder):
    with pytest.raises(ValueError, match="multiples of 16"):
        encoder.encode(torch.zeros(1, 3, 100, 96))
    with pytest.raises(ValueError, match="frames"):
        encoder.encode(torch.zeros(1, 3, 2, 64, 64))
    with pytest.raises(ValueError, match="latent"):
        encoder.decode(torch.zeros(1, 3, 1, 4, 4))


def test_real_preset_builds_the_wan22_vae():
    from models.wan_vae import Wan22VAE

    with torch.device("meta"):
        vae = build_image_encoder(wan22_ti2v_5b())
    assert isinstance(vae, Wan22VAE) and vae.z_dim == 48
