"""One PyTorch wrapper per bundle graph (docs/bundle.md, "Graphs and their IO").

Each wrapper's forward takes exactly the graph's inputs, positionally in the documented order, and returns
exactly its outputs, so the same module is exported and is the PyTorch side of `awam verify` (parity per
graph on identical inputs). Everything that depends only on the config and the weights is computed here,
once, and held as a constant buffer:
- the compact time modulation rows e0 [2, 6, D] for t = 0 and t = cfg.noise.timestep (the backbone's own
  `time_rows`, whose fp32 sinusoid matches the float64 reference to a few ulps);
- the RoPE cos/sin tables [L, head_dim/2] (float64 angles cast to fp32, models/rope.py);
- the scorer's positional embedding interpolated once to the fixed input grid (no Resize in the graph).
Shapes are for batch 1 (symbols as in docs/bundle.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from models.awam import AdaptiveWAM
from models.config import AWAMConfig
from runtime.manifest import GRAPH_IO  # graph kind -> (input names, output names): the runtime's contract

DYNAMIC_DIMS: dict[str, dict[str, dict[int, str]]] = {
    "scorer_traj": {"trajectories": {0: "N"}, "components": {0: "N"}}}
"""Graph kind -> {input or output name: {axis: symbol}} for the dims that stay symbolic."""


def segment_name(previous_exit: int, exit_block: int) -> str:
    return f"segment_{previous_exit}_{exit_block}"


def head_name(exit_block: int) -> str:
    return f"head_{exit_block}"


def token_grid(cfg: AWAMConfig) -> tuple[int, int, int]:
    """(F_lat, h / pt, w / pw) token grid of the backbone for the camera size."""
    pt, ph, pw = cfg.backbone.patch_size
    h, w = cfg.camera.latent_hw
    return cfg.camera.latent_frames // pt, h // ph, w // pw


class ImageEncoderGraph(nn.Module):
    """image f32 [1, 3, Hc, Wc] in [-1, 1] -> latent f32 [1, z, 1, h, w] (normalised)."""

    def __init__(self, model: AdaptiveWAM):
        super().__init__()
        if model.image_encoder is None:
            raise ValueError(f"preset '{model.cfg.name}': {model.image_encoder_missing}")
        encoder = model.image_encoder
        # the Wan2.2 VAE exports its single-image 2-D reduction (2-D weight copies only, reference §6.5)
        self.image_encoder = encoder.single_frame_encoder() if hasattr(encoder, "single_frame_encoder") else encoder

    def forward(self, image):
        return self.image_encoder(image)


class PrologueGraph(nn.Module):
    """latent [1, z, 1, h, w], video_noise [z, F-1, h, w], text_context [1, n, text_dim]
    -> hidden [1, L, D] (patch tokens of [latent; video_noise], frame-major), e0 [2, 6, D] (constant rows for
    t = 0 and t = t*), context [1, text_len, D] (text MLP of the zero-padded text context)."""

    def __init__(self, model: AdaptiveWAM):
        super().__init__()
        backbone = model.backbone
        self.patch_embedding = backbone.patch_embedding
        self.text_embedding = backbone.text_embedding
        self.text_len = backbone.cfg.text_len
        with torch.no_grad():
            _, e0 = backbone.time_rows(model.cfg.noise.timestep)
        self.register_buffer("e0_rows", e0.detach().clone())

    def forward(self, latent, video_noise, text_context):
        x = self.patch_embedding(torch.cat([latent, video_noise[None]], dim=2))
        hidden = x.flatten(2).transpose(1, 2)
        n = text_context.shape[1]
        context = self.text_embedding(nn.functional.pad(text_context, (0, 0, 0, self.text_len - n)))
        # "+ 0" gives the constant a node of its own: a graph output must not be a bare initializer.
        return hidden, self.e0_rows + 0.0, context


class SegmentGraph(nn.Module):
    """Blocks first_block+1 .. last_block: hidden [1, L, D], e0 [2, 6, D], context [1, T, D]
    -> hidden_out [1, L, D]. RoPE tables and the first-frame token count are constants."""

    def __init__(self, model: AdaptiveWAM, first_block: int, last_block: int):
        super().__init__()
        backbone = model.backbone
        if not 0 <= first_block < last_block <= len(backbone.blocks):
            raise ValueError(f"segment ({first_block}, {last_block}] outside 0..{len(backbone.blocks)}")
        self.blocks = nn.ModuleList(backbone.blocks[first_block:last_block])
        grid = token_grid(model.cfg)
        self.n_first = grid[1] * grid[2]
        cos, sin = backbone.rope(grid)
        self.register_buffer("rope_cos", cos.detach().clone())
        self.register_buffer("rope_sin", sin.detach().clone())

    def forward(self, hidden, e0, context):
        x = hidden
        for block in self.blocks:
            x = block(x, e0, self.n_first, context, self.rope_cos, self.rope_sin)
        return x


class HeadGraph(nn.Module):
    """hidden [1, L, D], ego_status [1, 8], history [1, 12], noise_init [1, 8, 3], noise_steps [1, 5, 8, 3]
    -> trajectory [1, 8, 3] (metres, radians): projection + all DDIM steps of one exit's head."""

    def __init__(self, model: AdaptiveWAM, exit_block: int):
        super().__init__()
        self.head = model.head_for(exit_block)

    def forward(self, hidden, ego_status, history, noise_init, noise_steps):
        return self.head.sample(hidden, ego_status, history, noise_init, noise_steps)


class ScorerImageGraph(nn.Module):
    """image [1, 3, Hs, Ws] ImageNet-normalised -> image_feature [1, Fs] = per scorer image encoder [CLS, mean
    patch token] (two encoders side by side in the blend EP form). Each encoder's positional embedding is
    interpolated once here and held as a constant, so the graph has no Resize. Holds the whole scorer but
    reads only its encoders; the exporter drops the trajectory weights."""

    def __init__(self, model: AdaptiveWAM):
        super().__init__()
        self.scorer = model.scorer
        with torch.no_grad():
            for i, encoder in enumerate(self.scorer.image_encoders()):
                self.register_buffer(f"fixed_pos_embed_{i}", encoder.fixed_pos_embed().detach().clone())

    def forward(self, image):
        pos = [getattr(self, f"fixed_pos_embed_{i}") for i in range(len(self.scorer.image_encoders()))]
        return self.scorer.image_feature(image, pos_embeds=pos)


class ScorerTrajGraph(nn.Module):
    """image_feature [1, Fs], trajectories [N, 8, 3] -> components [N, 6] (sigmoid; nc, dac, ddc, ttc, ep, comf).

    Holds the whole scorer but reads only its trajectory MLPs and heads; the exporter drops the unused
    image-encoder weights (checked by the bundle's parameter table)."""

    def __init__(self, model: AdaptiveWAM):
        super().__init__()
        self.scorer = model.scorer

    def forward(self, image_feature, trajectories):
        return self.scorer.components(image_feature, trajectories)


class VideoPrologueGraph(nn.Module):
    """--with-video. latent [1, z, 1, h, w], video_latent [z, F-1, h, w] (the noisy future frames),
    text_context [1, n, text_dim], timestep f32 [1] (the sampler step's integer t) -> hidden [1, L, D],
    e0 [2, 6, D], context [1, text_len, D] (as the prologue, with rows for t = 0 and t = timestep) and the
    time embedding rows e [2, D] the video head reads. The sinusoid runs in the graph (fp32 ops only)."""

    def __init__(self, model: AdaptiveWAM):
        super().__init__()
        self.backbone = model.backbone

    def forward(self, latent, video_latent, text_context, timestep):
        hidden, _ = self.backbone.patchify(torch.cat([latent, video_latent[None]], dim=2))
        e, e0 = self.backbone.time_rows(timestep)
        return hidden, e0, self.backbone.embed_text(text_context), e


class VideoHeadGraph(nn.Module):
    """--with-video. hidden [1, L, D] after the last block, e [2, D] -> velocity [1, z, F, h, w]
    (head + unpatchify; the first latent frame's velocity is computed and ignored, as in Wan)."""

    def __init__(self, model: AdaptiveWAM):
        super().__init__()
        self.backbone = model.backbone
        self.grid = token_grid(model.cfg)

    def forward(self, hidden, e):
        return self.backbone.video_head(hidden, e, self.grid[1] * self.grid[2], self.grid)


class ImageDecoderGraph(nn.Module):
    """--with-video. normalised latent [1, z, 1, h, w] -> image [1, 3, 1, Hc, Wc] in about [-1, 1]
    (unclamped; the runtime clamps)."""

    def __init__(self, model: AdaptiveWAM):
        super().__init__()
        if model.image_encoder is None:
            raise ValueError(f"preset '{model.cfg.name}': {model.image_encoder_missing}")
        self.image_encoder = model.image_encoder

    def forward(self, latent):
        return self.image_encoder.decode(latent)


@dataclass(frozen=True)
class GraphSpec:
    """One graph of a bundle: its name, kind (a GRAPH_IO key) and the wrapper that computes it."""

    name: str
    kind: str
    module: nn.Module

    @property
    def input_names(self) -> tuple[str, ...]:
        return GRAPH_IO[self.kind][0]

    @property
    def output_names(self) -> tuple[str, ...]:
        return GRAPH_IO[self.kind][1]

    @property
    def dynamic_dims(self) -> dict[str, dict[int, str]]:
        return DYNAMIC_DIMS.get(self.kind, {})

    def __call__(self, inputs: dict) -> dict:
        """Run the wrapper on {input name: tensor} -> {output name: tensor} (no grad)."""
        with torch.no_grad():
            out = self.module(*(inputs[name] for name in self.input_names))
        if not isinstance(out, tuple):
            out = (out,)
        return dict(zip(self.output_names, out))


def build_graphs(model: AdaptiveWAM, with_video: bool = False) -> list[GraphSpec]:
    """Every graph of the bundle for `model`, in run order: image encoder, prologue, scorer image, then per
    exit its segment and head, then the trajectory scorer (the text path is a table, export.text_table);
    with_video adds the video prologue, the video head and the image decoder. The model is put in eval mode."""
    model = model.eval()
    cfg = model.cfg
    graphs = []
    graphs.append(GraphSpec("image_encoder", "image_encoder", ImageEncoderGraph(model)))
    graphs.append(GraphSpec("prologue", "prologue", PrologueGraph(model)))
    graphs.append(GraphSpec("scorer_image", "scorer_image", ScorerImageGraph(model)))
    previous = 0
    for exit_block in cfg.exits:
        graphs.append(GraphSpec(segment_name(previous, exit_block), "segment",
                                SegmentGraph(model, previous, exit_block)))
        graphs.append(GraphSpec(head_name(exit_block), "head", HeadGraph(model, exit_block)))
        previous = exit_block
    graphs.append(GraphSpec("scorer_traj", "scorer_traj", ScorerTrajGraph(model)))
    if with_video:
        graphs += [GraphSpec("video_prologue", "video_prologue", VideoPrologueGraph(model)),
                   GraphSpec("video_head", "video_head", VideoHeadGraph(model)),
                   GraphSpec("image_decoder", "image_decoder", ImageDecoderGraph(model))]
    for spec in graphs:
        spec.module.eval()
    return graphs
