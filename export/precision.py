"""`--dtype fp16`: fp16 weights and matmuls, everything else in fp32, as the official autocast run keeps it.

The official Wan2.2 run casts the DiT to bf16 under CUDA autocast and keeps in float32, explicitly
(`wan/modules/model.py`: `torch.amp.autocast(dtype=torch.float32)` around the modulation, the gates and
the residual adds; `WanLayerNorm`/`WanRMSNorm` compute on `x.float()`), the residual stream, the norms,
the time embedding and modulation; flash attention keeps its softmax in fp32. We do the same with fp16
(bf16 is not an ONNX CPU/TensorRT-friendly type on every target) by swapping two module classes in place
(the state-dict keys do not change):
- every targeted `nn.Linear` becomes `HalfLinear`: weight and bias stored fp16, input cast to fp16, the
  product (and bias add) in fp16, the output cast back to fp32;
- every DiT `Attention` becomes `HalfAttention`: q, k, v in fp16 after the fp32 RMSNorm and RoPE, q k^T in
  fp16 (q pre-scaled by 1/sqrt(d), so the scores stay far below the fp16 range), softmax in fp32, the
  attention-weighted sum of v in fp16, output to fp32.
What stays fp32: norms (LayerNorm, RMSNorm), modulation and gates, residual adds, the time
embedding/projection (so e0 is fp32), RoPE tables, the patch embedding, the image encoder (the Wan2.2 VAE
runs fp32 in the official code too), the scorer (the small DINOv2 ViT) and the six trajectory heads: in
fp16 a head's five unrolled DDIM steps drifted up to 0.12 m between onnxruntime and PyTorch on the same
fp16 weights (352x640 real-width run), against 2e-5 m in fp32, for 35 M parameters each (the backbone
is 5 B). With fp32 heads the official head's fp32 RMSNorm upcast is moot (ours computes in fp32 as is).
Graph IO stays fp32, so an fp16 bundle has the same IO contract as an fp32 one.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from models.backbone import Attention as WanAttention

DTYPES = {"fp32": torch.float32, "fp16": torch.float16}

TOLERANCES_FP16 = {
    "image_encoder": {"atol": 1e-4, "rtol": 1e-4},
    "prologue": {"atol": 5e-3, "rtol": 1e-2},
    "segment": {"atol": 1e-2, "rtol": 1e-2},
    "head": {"atol": 2e-3, "rtol": 1e-4},
    "scorer_image": {"atol": 1e-4, "rtol": 1e-4},
    "scorer_traj": {"atol": 1e-5, "rtol": 1e-4},
}
"""Per graph kind, onnxruntime fp16 graph vs the PyTorch fp16 module (same arithmetic, different rounding
order: onnxruntime's CPU provider runs most fp16 ops as fp32 kernels between inserted Casts, PyTorch's
fp16 GEMM rounds differently). The graphs left in fp32 (image encoder, heads, scorer) keep the fp32
tolerances. Measured on the 352x640 real-width run (notes): prologue context 9.8e-4, segments 1.5e-4 max
abs; the fp16 heads (tried first) drifted 0.12 m from their own fp16 PyTorch run through five DDIM steps,
hence fp32 heads."""

END_TO_END_TOLERANCES_FP16 = {"trajectory_m": 0.02, "q_points": 0.2}


class HalfLinear(nn.Linear):
    """nn.Linear with fp16 weight/bias: fp16 product, fp32 in and out.

    The product runs on the 2-D view [tokens, in] so that the exporter emits Gemm(transB=1) on the stored
    weight; on 3-D input it emits MatMul with a constant-folded transposed copy of every weight, which
    costs one more copy of the segment's weights at export time."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        flat = x.reshape(-1, x.shape[-1]).to(self.weight.dtype)
        return F.linear(flat, self.weight, self.bias).reshape(*x.shape[:-1], self.out_features).float()


class HalfAttention(WanAttention):
    """The DiT attention with an fp16 core and an fp32 softmax (see the module docstring)."""

    def forward(self, x, context, cos=None, sin=None):
        from models.rope import apply_rope

        heads = (self.num_heads, -1)
        q = self.norm_q(self.q(x)).unflatten(-1, heads)
        k = self.norm_k(self.k(context)).unflatten(-1, heads)
        v = self.v(context).unflatten(-1, heads)
        if cos is not None:
            q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        half = self.q.weight.dtype
        scale = q.shape[-1] ** -0.5
        q, k, v = ((q * scale).to(half).transpose(1, 2), k.to(half).transpose(1, 2), v.to(half).transpose(1, 2))
        weights = torch.softmax((q @ k.transpose(-1, -2)).float(), dim=-1).to(half)
        out = (weights @ v).float()
        return self.o(out.transpose(1, 2).flatten(2))


def to_half(module: nn.Module) -> nn.Module:
    """Convert `module` in place (meta or real): its Linears to HalfLinear (fp16 params), its DiT
    attentions to HalfAttention. Other parameters keep their dtype."""
    for sub in module.modules():
        if type(sub) is nn.Linear:
            sub.__class__ = HalfLinear
            sub.half()
        elif type(sub) is WanAttention:
            sub.__class__ = HalfAttention
    return module


def half_targets(model) -> list[nn.Module]:
    """The parts of an AdaptiveWAM that --dtype fp16 converts: the DiT blocks and the text MLP."""
    return [*model.backbone.blocks, model.backbone.text_embedding]
