"""Wan2.2 VAE (reference `wan22_ti2v5b.md` §6), state-dict compatible with `WanVAE_` of the official
`wan/modules/vae2_2.py`, so `Wan2.2_VAE.pth` loads by name (`load_official_vae`).

Modules and keys follow the official layout: `encoder.*` (Encoder3d), `conv1.*` (96 -> 96, k1, mu | log_var),
`conv2.*` (48 -> 48, k1) and `decoder.*` (Decoder3d); totals for the TI2V-5B arguments are checked against
`tests/data/wan22_vae_state_dict.tsv` on the meta device. Shapes: image [B, 3, H, W] in [-1, 1], H and W
multiples of 16; latent [B, z, 1, H/16, W/16], normalised z = (mu - mean) * (1 / std) with the per-channel
statistics of `models/data/wan22_vae_latent_stats.json` (official `Wan2_2_VAE.__init__`, vae2_2.py L904/L958).

Two forward paths over the same weights:
- the 3-D causal modules (`encode_causal`, `decode`) run the official *first chunk* of a clip: frame 0
  alone with every cache empty, exactly what `WanVAE_.encode` / `.decode` do for one image / one latent
  frame (§6.5). They accept T = 1 only;
- the single-image 2-D reduction (`encode`, and `SingleFrameEncoder2d`, the exported graph): k=3 causal
  convs become Conv2d with the last temporal tap `weight[:, :, 2]`, k=1 convs use `weight[:, :, 0]`,
  `time_conv` is unused, AvgDown3D with ft = 2 becomes zero even channels and the 2x2 average pool of
  each input channel in the odd ones, written as space-to-depth + zero channels + group mean (rank <= 6,
  never the official 8-D view).

Differences from the official code that do not change the numbers it computes:
- no chunk loop and no feature caches: only the first chunk exists for one frame, and its caches start
  empty (a cache only replaces the causal zero padding for later chunks);
- `time_conv` of downsample3d is skipped on the first chunk by the official code (it only fills the
  cache); upsample3d's `time_conv` likewise ("Rep" marker); so neither runs here, but both are built so
  their weights load;
- the 2-D path slices `conv1` to its first z rows (mu) instead of computing log_var and chunking: every
  output channel of a convolution is computed independently;
- `Upsample(mode='nearest-exact')` at scale 2 picks source index floor((i + 0.5) / 2) = i // 2, which is
  plain nearest; `nn.Upsample` with mode 'nearest-exact' is kept anyway;
- dropout (p = 0 in every Wan2.2 build) is an `nn.Dropout` in eval mode, as in the official module;
- the latent statistics are plain values, not tensors of the state dict (the official file does not hold
  them), read from the json for z = 48; a reduced test build with another z gets mean 0, std 1 unless
  statistics are passed. 1 / std is computed in float32 as the official `1.0 / std`.
The fp32 CUDA autocast of `Wan2_2_VAE.encode` is a no-op for fp32 weights; everything here is fp32.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from models.config import ImageEncoderConfig
from models.image_encoder import single_image
from models.safetensors_loader import load_official_pth

STATS_PATH = Path(__file__).resolve().parent / "data" / "wan22_vae_latent_stats.json"
TEMPORAL_DOWNSAMPLE = (False, True, True)
"""TI2V-5B `temperal_downsample` (Wan2_2_VAE default); the decoder uses it reversed."""
NUM_RES_BLOCKS = 2
PATCH = 2
STRIDE = 16


def load_latent_stats(z_dim: int = 48) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean [48], std [48]) float32 from models/data/wan22_vae_latent_stats.json."""
    data = json.loads(STATS_PATH.read_text(encoding="utf-8"))
    mean = torch.tensor([float(v) for v in data["mean"]], dtype=torch.float32, device="cpu")
    std = torch.tensor([float(v) for v in data["std"]], dtype=torch.float32, device="cpu")
    if mean.shape != (z_dim,) or std.shape != (z_dim,) or not bool((std > 0).all()):
        raise ValueError(f"{STATS_PATH}: expected {z_dim} means and {z_dim} positive stds, "
                         f"got {tuple(mean.shape)} / {tuple(std.shape)}")
    return mean, std


# ------------------------------------------------------------------------------------------- 3-D modules

class CausalConv3d(nn.Conv3d):
    """Conv3d with no built-in padding: pads W and H symmetrically and T 2*p_t in front, 0 behind (zeros:
    the first chunk's empty cache)."""

    def __init__(self, in_dim: int, out_dim: int, kernel, stride=1, padding=0):
        super().__init__(in_dim, out_dim, kernel, stride=stride, padding=padding)
        p = self.padding
        self._causal_pad = (p[2], p[2], p[1], p[1], 2 * p[0], 0)
        self.padding = (0, 0, 0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(F.pad(x, self._causal_pad))


class RMSNorm(nn.Module):
    """F.normalize over channels * sqrt(C) * gamma; gamma [C, 1, 1, 1] (video) or [C, 1, 1] (images)."""

    def __init__(self, dim: int, images: bool):
        super().__init__()
        self.scale = dim ** 0.5
        self.gamma = nn.Parameter(torch.ones((dim, 1, 1) if images else (dim, 1, 1, 1)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(x, dim=1) * self.scale * self.gamma


def _per_frame(fn, x: torch.Tensor) -> torch.Tensor:
    """Apply a [N, C, H, W] function to every frame of [B, C, T, H, W]."""
    b, _, t = x.shape[:3]
    y = fn(x.transpose(1, 2).flatten(0, 1))
    return y.unflatten(0, (b, t)).transpose(1, 2)


class Resample(nn.Module):
    """downsample2d/3d: ZeroPad2d(0, 1, 0, 1) + Conv2d stride 2 per frame (keys resample.1.*); upsample2d/3d:
    nearest x2 + Conv2d 3x3 per frame. The 3d modes add `time_conv`, which the first chunk does not run."""

    def __init__(self, dim: int, mode: str):
        super().__init__()
        self.mode = mode
        if mode.startswith("downsample"):
            self.resample = nn.Sequential(nn.ZeroPad2d((0, 1, 0, 1)), nn.Conv2d(dim, dim, 3, stride=2))
        elif mode.startswith("upsample"):
            self.resample = nn.Sequential(nn.Upsample(scale_factor=(2.0, 2.0), mode="nearest-exact"),
                                          nn.Conv2d(dim, dim, 3, padding=1))
        else:
            raise ValueError(f"unknown resample mode {mode!r}")
        if mode == "downsample3d":
            self.time_conv = CausalConv3d(dim, dim, (3, 1, 1), stride=(2, 1, 1))
        elif mode == "upsample3d":
            self.time_conv = CausalConv3d(dim, dim * 2, (3, 1, 1), padding=(1, 0, 0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _per_frame(self.resample, x)


class ResidualBlock(nn.Module):
    """residual = [RMSNorm, SiLU, CausalConv3d k3, RMSNorm, SiLU, Dropout, CausalConv3d k3]; shortcut =
    CausalConv3d k1 when in != out; output residual + shortcut."""

    def __init__(self, in_dim: int, out_dim: int, dropout: float = 0.0):
        super().__init__()
        self.residual = nn.Sequential(
            RMSNorm(in_dim, images=False), nn.SiLU(), CausalConv3d(in_dim, out_dim, 3, padding=1),
            RMSNorm(out_dim, images=False), nn.SiLU(), nn.Dropout(dropout),
            CausalConv3d(out_dim, out_dim, 3, padding=1))
        self.shortcut = CausalConv3d(in_dim, out_dim, 1) if in_dim != out_dim else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.residual(x) + self.shortcut(x)


class AttentionBlock(nn.Module):
    """Per-frame single-head self-attention over H*W tokens (scale 1/sqrt(C)), 1x1 conv projections."""

    def __init__(self, dim: int):
        super().__init__()
        self.norm = RMSNorm(dim, images=True)
        self.to_qkv = nn.Conv2d(dim, dim * 3, 1)
        self.proj = nn.Conv2d(dim, dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + _per_frame(lambda f: attention_2d(f, self.norm.scale, self.norm.gamma, self.to_qkv.weight,
                                                     self.to_qkv.bias, self.proj.weight, self.proj.bias), x)


class AvgDown3D(nn.Module):
    """Parameter-free shortcut: zero-pad T in front to a multiple of ft, fold (t, h, w) offsets into channels
    as c * (ft fs^2) + t_off fs^2 + h_off fs + w_off, average groups of in * ft fs^2 / out channels."""

    def __init__(self, in_dim: int, out_dim: int, factor_t: int, factor_s: int):
        super().__init__()
        self.out_dim, self.ft, self.fs = out_dim, factor_t, factor_s
        factor = factor_t * factor_s * factor_s
        if in_dim * factor % out_dim:
            raise ValueError(f"AvgDown3D: {in_dim} * {factor} channels do not split into {out_dim} groups")
        self.group = in_dim * factor // out_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ft, fs = self.ft, self.fs
        x = F.pad(x, (0, 0, 0, 0, (ft - x.shape[2] % ft) % ft, 0))
        b, c, t, h, w = x.shape
        x = x.view(b, c, t // ft, ft, h // fs, fs, w // fs, fs).permute(0, 1, 3, 5, 7, 2, 4, 6)
        x = x.reshape(b, self.out_dim, self.group, t // ft, h // fs, w // fs)
        return x.mean(dim=2)


class DupUp3D(nn.Module):
    """Parameter-free shortcut of the decoder: repeat channels, unfold them into (t, h, w) offsets; on the
    first chunk keep the last ft - 1 .. frames (one frame for ft = 2)."""

    def __init__(self, in_dim: int, out_dim: int, factor_t: int, factor_s: int):
        super().__init__()
        self.out_dim, self.ft, self.fs = out_dim, factor_t, factor_s
        factor = factor_t * factor_s * factor_s
        if out_dim * factor % in_dim:
            raise ValueError(f"DupUp3D: {out_dim} * {factor} channels are no multiple of {in_dim}")
        self.repeats = out_dim * factor // in_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ft, fs = self.ft, self.fs
        x = x.repeat_interleave(self.repeats, dim=1)
        b, _, t, h, w = x.shape
        x = x.view(b, self.out_dim, ft, fs, fs, t, h, w).permute(0, 1, 5, 2, 6, 3, 7, 4)
        x = x.reshape(b, self.out_dim, t * ft, h * fs, w * fs)
        return x[:, :, ft - 1:]


class DownResidualBlock(nn.Module):
    """num_res_blocks ResidualBlocks (+ Resample when down_flag) plus the AvgDown3D shortcut of the input."""

    def __init__(self, in_dim: int, out_dim: int, dropout: float, mult: int, temporal: bool, down_flag: bool):
        super().__init__()
        self.avg_shortcut = AvgDown3D(in_dim, out_dim, 2 if temporal else 1, 2 if down_flag else 1)
        blocks = []
        for _ in range(mult):
            blocks.append(ResidualBlock(in_dim, out_dim, dropout))
            in_dim = out_dim
        if down_flag:
            blocks.append(Resample(out_dim, "downsample3d" if temporal else "downsample2d"))
        self.downsamples = nn.Sequential(*blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.downsamples(x) + self.avg_shortcut(x)


class UpResidualBlock(nn.Module):
    """mult ResidualBlocks (+ Resample when up_flag) plus, when up_flag, the DupUp3D shortcut."""

    def __init__(self, in_dim: int, out_dim: int, dropout: float, mult: int, temporal: bool, up_flag: bool):
        super().__init__()
        self.avg_shortcut = DupUp3D(in_dim, out_dim, 2 if temporal else 1, 2) if up_flag else None
        blocks = []
        d = in_dim
        for _ in range(mult):
            blocks.append(ResidualBlock(d, out_dim, dropout))
            d = out_dim
        if up_flag:
            blocks.append(Resample(out_dim, "upsample3d" if temporal else "upsample2d"))
        self.upsamples = nn.Sequential(*blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.upsamples(x)
        return out if self.avg_shortcut is None else out + self.avg_shortcut(x)


def _widths(channels: tuple[int, ...]) -> tuple[int, list[int]]:
    dim = channels[0]
    if any(c % dim for c in channels):
        raise ValueError(f"wan2.2-vae channels {channels} must be multiples of the first (dim * dim_mult)")
    return dim, [c // dim for c in channels]


class Encoder3d(nn.Module):
    """conv1 (12 -> dim, k3), downsamples, middle (Res, Attention, Res), head (RMSNorm, SiLU, conv k3 -> 2z)."""

    def __init__(self, dim: int, z2: int, dim_mult: list[int], dropout: float = 0.0):
        super().__init__()
        dims = [dim * u for u in [1] + dim_mult]
        self.conv1 = CausalConv3d(3 * PATCH * PATCH, dims[0], 3, padding=1)
        blocks = []
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            temporal = TEMPORAL_DOWNSAMPLE[i] if i < len(TEMPORAL_DOWNSAMPLE) else False
            blocks.append(DownResidualBlock(a, b, dropout, NUM_RES_BLOCKS, temporal, i != len(dim_mult) - 1))
        self.downsamples = nn.Sequential(*blocks)
        c = dims[-1]
        self.middle = nn.Sequential(ResidualBlock(c, c, dropout), AttentionBlock(c), ResidualBlock(c, c, dropout))
        self.head = nn.Sequential(RMSNorm(c, images=False), nn.SiLU(), CausalConv3d(c, z2, 3, padding=1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.middle(self.downsamples(self.conv1(x))))


class Decoder3d(nn.Module):
    """conv1 (z -> 4 dec_dim, k3), middle, upsamples (num_res_blocks + 1 ResidualBlocks each), head -> 12."""

    def __init__(self, dim: int, z_dim: int, dim_mult: list[int], dropout: float = 0.0):
        super().__init__()
        dims = [dim * u for u in [dim_mult[-1]] + dim_mult[::-1]]
        temporal_up = TEMPORAL_DOWNSAMPLE[::-1]
        self.conv1 = CausalConv3d(z_dim, dims[0], 3, padding=1)
        c = dims[0]
        self.middle = nn.Sequential(ResidualBlock(c, c, dropout), AttentionBlock(c), ResidualBlock(c, c, dropout))
        blocks = []
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            temporal = temporal_up[i] if i < len(temporal_up) else False
            blocks.append(UpResidualBlock(a, b, dropout, NUM_RES_BLOCKS + 1, temporal, i != len(dim_mult) - 1))
        self.upsamples = nn.Sequential(*blocks)
        self.head = nn.Sequential(RMSNorm(dims[-1], images=False), nn.SiLU(),
                                  CausalConv3d(dims[-1], 3 * PATCH * PATCH, 3, padding=1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.upsamples(self.middle(self.conv1(x))))


def patchify(x: torch.Tensor) -> torch.Tensor:
    """[B, C, (T,) H, W] -> [B, 4C, (T,) H/2, W/2], channel c*4 + r*2 + q (r = w offset, q = h offset)."""
    if x.dim() == 5:
        return _per_frame(patchify, x)
    b, c, h, w = x.shape
    x = x.view(b, c, h // 2, 2, w // 2, 2).permute(0, 1, 5, 3, 2, 4)
    return x.reshape(b, c * 4, h // 2, w // 2)


def unpatchify(x: torch.Tensor) -> torch.Tensor:
    """Inverse of patchify: [B, 4C, (T,) h, w] -> [B, C, (T,) 2h, 2w]."""
    if x.dim() == 4:
        b, c4, h, w = x.shape
        x = x.view(b, c4 // 4, 2, 2, h, w).permute(0, 1, 4, 3, 5, 2)
        return x.reshape(b, c4 // 4, h * 2, w * 2)
    return _per_frame(unpatchify, x)


# ------------------------------------------------------------------------------------------- 2-D reduction

def rms_2d(x: torch.Tensor, scale: float, gamma: torch.Tensor) -> torch.Tensor:
    return F.normalize(x, dim=1) * scale * gamma.reshape(-1, 1, 1)


def attention_2d(x, scale, gamma, w_qkv, b_qkv, w_proj, b_proj) -> torch.Tensor:
    """The AttentionBlock's residual branch on frames [N, C, H, W] (the official reshape and chunk order)."""
    n, c, h, w = x.shape
    qkv = F.conv2d(rms_2d(x, scale, gamma), w_qkv, b_qkv)
    q, k, v = qkv.reshape(n, 1, c * 3, h * w).permute(0, 1, 3, 2).contiguous().chunk(3, dim=-1)
    out = F.scaled_dot_product_attention(q, k, v)
    return F.conv2d(out.squeeze(1).permute(0, 2, 1).reshape(n, c, h, w), w_proj, b_proj)


def avg_down_2d(x: torch.Tensor, out_dim: int, ft: int, fs: int) -> torch.Tensor:
    """AvgDown3D on one frame [B, C, H, W]: the ft - 1 zero frames padded in front fold into zero channels."""
    b, c, h, w = x.shape
    s = x.view(b, c, h // fs, fs, w // fs, fs).permute(0, 1, 3, 5, 2, 4).reshape(b, c, fs * fs, h // fs, w // fs)
    if ft > 1:
        s = torch.cat([s.new_zeros(b, c, (ft - 1) * fs * fs, h // fs, w // fs), s], dim=2)
    return s.reshape(b, out_dim, -1, h // fs, w // fs).mean(dim=2)


def _conv_2d(conv: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    """(weight [O, I, kh, kw], bias) of the 2-D form: last temporal tap of a causal conv, or a Conv2d as is."""
    w = conv.weight
    return (w[:, :, -1] if w.dim() == 5 else w), conv.bias


def encoder_2d_tensors(vae: "Wan22VAE") -> dict[str, torch.Tensor]:
    """Every tensor the single-image encoder reads, keyed like the state dict ('.weight' 2-D)."""
    out = {}
    for name, module in vae.encoder.named_modules():
        key = f"encoder.{name}" if name else "encoder"
        if isinstance(module, (nn.Conv3d, nn.Conv2d)):
            if isinstance(module, nn.Conv3d) and name.endswith("time_conv"):
                continue  # unused on the first chunk
            w, b = _conv_2d(module)
            out[f"{key}.weight"], out[f"{key}.bias"] = w, b
        elif isinstance(module, RMSNorm):
            out[f"{key}.gamma"] = module.gamma.reshape(-1)
    z = vae.z_dim
    out["conv1.weight"] = vae.conv1.weight[:z, :, 0]
    out["conv1.bias"] = vae.conv1.bias[:z]
    like = vae.conv1.bias
    device = "cpu" if like.is_meta else like.device
    out["latent_mean"] = vae.latent_mean.to(device=device, dtype=like.dtype)
    out["latent_inv_std"] = vae.latent_inv_std.to(device=device, dtype=like.dtype)
    return out


def encode_2d(vae: "Wan22VAE", t: dict[str, torch.Tensor], image: torch.Tensor) -> torch.Tensor:
    """The single-image encoder on RGB [B, 3, H, W] with 2-D tensors `t` -> normalised latent [B, z, 1, h, w].

    Walks the 3-D module tree of `vae` for the topology (flags, widths) and reads every weight from `t`."""
    enc = vae.encoder

    def conv(x, key, **kw):
        return F.conv2d(x, t[f"{key}.weight"], t[f"{key}.bias"], **kw)

    def residual(x, block: ResidualBlock, key: str):
        h = x if isinstance(block.shortcut, nn.Identity) else conv(x, f"{key}.shortcut")
        r = block.residual
        y = conv(F.silu(rms_2d(x, r[0].scale, t[f"{key}.residual.0.gamma"])), f"{key}.residual.2", padding=1)
        y = conv(F.silu(rms_2d(y, r[3].scale, t[f"{key}.residual.3.gamma"])), f"{key}.residual.6", padding=1)
        return y + h

    x = conv(patchify(image), "encoder.conv1", padding=1)
    for i, down in enumerate(enc.downsamples):
        key = f"encoder.downsamples.{i}"
        x_in = x
        for j, module in enumerate(down.downsamples):
            if isinstance(module, ResidualBlock):
                x = residual(x, module, f"{key}.downsamples.{j}")
            else:
                x = conv(F.pad(x, (0, 1, 0, 1)), f"{key}.downsamples.{j}.resample.1", stride=2)
        avg = down.avg_shortcut
        x = x + avg_down_2d(x_in, avg.out_dim, avg.ft, avg.fs)
    x = residual(x, enc.middle[0], "encoder.middle.0")
    attn = enc.middle[1]
    x = x + attention_2d(x, attn.norm.scale, t["encoder.middle.1.norm.gamma"], t["encoder.middle.1.to_qkv.weight"],
                         t["encoder.middle.1.to_qkv.bias"], t["encoder.middle.1.proj.weight"],
                         t["encoder.middle.1.proj.bias"])
    x = residual(x, enc.middle[2], "encoder.middle.2")
    x = conv(F.silu(rms_2d(x, enc.head[0].scale, t["encoder.head.0.gamma"])), "encoder.head.2", padding=1)
    mu = conv(x, "conv1")
    z = (mu - t["latent_mean"].view(1, -1, 1, 1)) * t["latent_inv_std"].view(1, -1, 1, 1)
    return z[:, :, None]


# ------------------------------------------------------------------------------------------- the VAE

class Wan22VAE(nn.Module):
    """encoder + conv1 + conv2 + decoder of `WanVAE_` (TI2V-5B: channels (160, 320, 640, 640), decoder_dim
    256, z 48), with the image-encoder interface of models.image_encoder (encode / decode / forward)."""

    def __init__(self, cfg: ImageEncoderConfig, latent_mean: torch.Tensor | None = None,
                 latent_std: torch.Tensor | None = None):
        super().__init__()
        dim, mult = _widths(tuple(cfg.channels))
        self.cfg, self.z_dim = cfg, cfg.z_dim
        self.encoder = Encoder3d(dim, 2 * cfg.z_dim, mult)
        self.conv1 = CausalConv3d(2 * cfg.z_dim, 2 * cfg.z_dim, 1)
        self.conv2 = CausalConv3d(cfg.z_dim, cfg.z_dim, 1)
        self.decoder = Decoder3d(cfg.decoder_dim, cfg.z_dim, mult)
        if latent_mean is None:
            if cfg.z_dim == 48:
                latent_mean, latent_std = load_latent_stats(48)
            else:
                latent_mean, latent_std = [0.0] * cfg.z_dim, [1.0] * cfg.z_dim
        mean = [float(v) for v in torch.as_tensor(latent_mean, device="cpu").reshape(-1).tolist()]
        std = [float(v) for v in torch.as_tensor(latent_std, device="cpu").reshape(-1).tolist()]
        if len(mean) != cfg.z_dim or len(std) != cfg.z_dim or min(std) <= 0:
            raise ValueError(f"latent statistics need {cfg.z_dim} means and {cfg.z_dim} positive stds")
        # Not in Wan2.2_VAE.pth (the official code hard-codes them): plain values, so that a model built on
        # the meta device and materialised with to_empty() still has them.
        self._latent_stats = (tuple(mean), tuple(std))

    @property
    def latent_mean(self) -> torch.Tensor:
        """[z] float32 on the CPU."""
        return torch.tensor(self._latent_stats[0], dtype=torch.float32, device="cpu")

    @property
    def latent_std(self) -> torch.Tensor:
        return torch.tensor(self._latent_stats[1], dtype=torch.float32, device="cpu")

    @property
    def latent_inv_std(self) -> torch.Tensor:
        """1 / std computed in float32, as the official scale = [mean, 1.0 / std]."""
        return 1.0 / self.latent_std

    def _stats_like(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        shape = (1, -1) + (1,) * (x.dim() - 2)
        return (self.latent_mean.to(x).view(shape), self.latent_inv_std.to(x).view(shape))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.encode(image)

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """RGB [B, 3, H, W] (or [B, 3, 1, H, W]) in [-1, 1] -> normalised latent [B, z, 1, H/16, W/16] (2-D path)."""
        return encode_2d(self, encoder_2d_tensors(self), single_image(image))

    def encode_causal(self, image: torch.Tensor) -> torch.Tensor:
        """The same through the 3-D causal modules (the official first chunk); for parity checks."""
        x = patchify(single_image(image)[:, :, None])
        mu = self.conv1(self.encoder(x))[:, :self.z_dim]
        mean, inv_std = self._stats_like(mu)
        return (mu - mean) * inv_std

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """Normalised latent [B, z, 1, h, w] -> RGB [B, 3, 1, 16h, 16w] (unclamped; Wan2_2_VAE clamps to
        [-1, 1]). The official first chunk: z / (1 / std) + mean, conv2, the decoder, unpatchify."""
        if latent.dim() != 5 or latent.shape[1] != self.z_dim or latent.shape[2] != 1:
            raise ValueError(f"expected latent [B, {self.z_dim}, 1, h, w], got {tuple(latent.shape)}")
        mean, inv_std = self._stats_like(latent)
        z = latent / inv_std + mean
        return unpatchify(self.decoder(self.conv2(z)))

    def single_frame_encoder(self) -> "SingleFrameEncoder2d":
        """The exported image-encoder graph's module: the 2-D reduction with its own weight copies."""
        return SingleFrameEncoder2d(self)


class SingleFrameEncoder2d(nn.Module):
    """image [B, 3, H, W] -> latent [B, z, 1, H/16, W/16]: `encode_2d` over 2-D copies of the weights held
    as buffers (53,878,048 values for TI2V-5B, §6.1; time_conv, log_var rows and the decoder are not kept)."""

    def __init__(self, vae: Wan22VAE):
        super().__init__()
        self._vae = [vae]  # topology only; a list keeps it out of this module's state
        self._keys = []
        for i, (key, tensor) in enumerate(encoder_2d_tensors(vae).items()):
            self.register_buffer(f"t{i}", tensor.detach().contiguous().clone())
            self._keys.append(key)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {key: getattr(self, f"t{i}") for i, key in enumerate(self._keys)}

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return encode_2d(self._vae[0], self.tensors(), single_image(image))


def load_official_vae(vae: Wan22VAE, path) -> None:
    """Load `Wan2.2_VAE.pth` (a plain state dict of tensors) by name, strictly, never unpickling objects."""
    state = load_official_pth(path, vae.state_dict())
    vae.load_state_dict({k: v.float() for k, v in state.items()}, strict=True)
