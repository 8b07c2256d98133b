"""Named, JSON-serializable model presets.

Every number that shapes the network, the video-noise level, the exits and the Gamma weights lives here,
not in code. A config round-trips through `to_dict` / `from_dict` unchanged, and a checkpoint or a bundle
manifest carries it verbatim.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

COMPONENTS = ("nc", "dac", "ddc", "ttc", "ep", "comf")
"""Order of the scorer's six outputs and of every components vector in the project."""


@dataclass(frozen=True)
class BackboneConfig:
    """Wan2.2 DiT shape. head_dim = dim // num_heads; RoPE splits it into frame/row/column pair groups."""

    dim: int
    ffn_dim: int
    num_heads: int
    num_layers: int
    in_dim: int
    out_dim: int
    patch_size: tuple[int, int, int] = (1, 2, 2)
    text_len: int = 512
    text_dim: int = 4096
    freq_dim: int = 256
    eps: float = 1e-6
    rope_max_positions: int = 1024

    def __post_init__(self) -> None:
        if self.num_heads < 1 or self.dim % self.num_heads or (self.dim // self.num_heads) % 2:
            raise ValueError(f"backbone dim {self.dim} must split into {self.num_heads} heads of even width")
        if self.dim // self.num_heads < 6:
            raise ValueError("backbone head width must be >= 6 (RoPE needs frame, row and column pairs)")
        if self.freq_dim < 2 or self.freq_dim % 2:
            raise ValueError(f"backbone freq_dim must be a positive even number, got {self.freq_dim}")

    @property
    def head_dim(self) -> int:
        return self.dim // self.num_heads


@dataclass(frozen=True)
class CameraConfig:
    """Backbone camera input: width x height in pixels (multiples of 32), RGB, scaled to [-1, 1].

    num_frames video frames (current + future at 2 Hz) map to 1 + (num_frames - 1) // vae_stride[0] latent
    frames of size (height / 16, width / 16).
    """

    width: int
    height: int
    num_frames: int = 9
    vae_stride: tuple[int, int, int] = (4, 16, 16)

    @property
    def latent_frames(self) -> int:
        return 1 + (self.num_frames - 1) // self.vae_stride[0]

    @property
    def latent_hw(self) -> tuple[int, int]:
        return self.height // self.vae_stride[1], self.width // self.vae_stride[2]


@dataclass(frozen=True)
class ImageEncoderConfig:
    """Single-frame encoder. kind 'tiny-conv' (stride-16 conv stand-in) or 'wan2.2-vae' (models/wan_vae.py).

    channels: the four stage widths (tiny-conv), or the Wan2.2 VAE encoder's dim * dim_mult (160, 320, 640,
    640 for TI2V-5B). decoder_dim: the Wan2.2 VAE decoder's base width dec_dim (unused by tiny-conv).
    """

    kind: str
    z_dim: int
    channels: tuple[int, ...] = (16, 32, 48, 64)
    decoder_dim: int = 256


@dataclass(frozen=True)
class TextConfig:
    """Text context. kind 'tiny-transformer' (word/digit tokenizer + small encoder) or 'umt5-xxl' (external).

    The encoder outputs [n_tokens, text_dim]; the backbone zero-pads it to text_len rows.
    """

    kind: str
    n_tokens: int
    width: int = 64
    num_layers: int = 2
    num_heads: int = 4


@dataclass(frozen=True)
class HeadConfig:
    """ReCogDrive-style action DiT at every exit (small preset: 8 x 48 = 384 wide, 16 layers)."""

    width: int = 384
    num_layers: int = 16
    num_heads: int = 8
    mlp_hidden: int = 1024
    dit_output_dim: int = 512
    horizon: int = 8
    action_dim: int = 3
    history_frames: int = 4
    ego_status_dim: int = 8
    train_steps: int = 100
    ddim_timesteps: tuple[int, ...] = (80, 60, 40, 20, 0)
    ddim_eta: float = 0.0
    noise_clip: float = 1.0
    min_sampling_std: float = 1e-4
    start_noise_scale: float = 1.0
    """The DDIM start is x_T = start_noise_scale * noise_init (a sampling temperature on the start only; 1:
    ReCogDrive's N(0, I) start). Below 1 the sampler starts nearer the prior's plan (the centre of the
    target box), which pays when the prior is already good (models/default/experiments.md); GRPO's rollouts
    start from the same scaled draw. Part of the head graph, so the runtime's draws are unchanged."""
    # Min-max normalisation to [-1, 1] (NAVSIM statistics): x, y, heading. The box of the trajectories
    # themselves (the scorer's input scaling; the head's target box when target == "absolute").
    norm_min: tuple[float, float, float] = (-1.57, -19.68, -1.67)
    norm_range: tuple[float, float, float] = (66.74, 42.0, 3.53)
    target: str = "absolute"
    """What the DiT denoises. "absolute": the poses, min-max normalised by norm_min / norm_range (ReCogDrive).
    "cv-residual": the poses minus the constant-velocity extrapolation of the current velocity
    (vx t_k, vy t_k, 0) with t_k = k * pose_interval_s and (vx, vy) = ego_status[4:6], normalised by
    residual_min / residual_range: at highway speeds the residual spans a third of the absolute range, so
    the same eps error costs a third of the metres.
    "ego-mlp-residual": the poses minus the plan of the head's own ego-status MLP (`ego_prior`, the network of
    models/ego_mlp.py, trained alone on the same scenes and frozen), normalised by prior_residual_min /
    prior_residual_range: the DiT corrects the ego-state plan within that box and cannot leave it.
    "road-mlp-residual": the same with a camera-informed prior: the head's ego-status MLP is given also an
    estimate of the road ahead that its `road_readout` (models/road_prior.py) reads from the head's own exit
    tokens; both are trained out of fold before the heads, then frozen."""
    prediction: str = "eps"
    """What the DiT outputs: "eps", the noise (ReCogDrive, DDPM), or "sample", the clean normalised target
    x0 (diffusers' prediction_type "sample"); the sampler turns either into eps for the same DDIM update."""
    pose_interval_s: float = 0.5
    residual_min: tuple[float, float, float] = (-42.0, -25.0, -1.8)
    residual_range: tuple[float, float, float] = (60.0, 50.0, 3.6)
    """The residual box covers every expert of the 3,000 seed-0 training scenes (scenes/): residual x
    -38.1 ... 14.0 m (hard braking from 26 m/s reaches -38), y -20.6 ... 23.0 m, heading +-1.68 rad."""
    prior_hidden: int = 512
    """Hidden width of the ego prior (targets "ego-mlp-residual", "road-mlp-residual"); the baseline's width."""
    road_readout_channels: int = 32
    """Channels per token of the road readout (target "road-mlp-residual")."""
    prior_residual_min: tuple[float, float, float] = (-8.4, -5.0, -0.36)
    prior_residual_range: tuple[float, float, float] = (12.0, 10.0, 0.72)
    """The box of the correction to the ego prior's plan (target "ego-mlp-residual"): x -8.4 ... 3.6 m,
    y +-5 m, heading +-0.36 rad, a fifth of the constant-velocity residual box on each axis."""
    plan_fit: str = "none"
    """What the sampler does with the denoised plan. "none": returns it (ReCogDrive). "kinematic-cubic": returns
    its least-squares fit by x(t), y(t) = v t + c2 t^2 + c3 t^3 with (vx, vy) = ego_status[4:6] the current
    velocity, and heading(t) = d1 t + d2 t^2 + d3 t^3, at t_k = k * pose_interval_s: a plan that leaves at
    the current speed with a linear acceleration profile, which the tracker can follow within NAVSIM's
    comfort bounds. A fixed linear map of the plan (two T x T matrices and the velocity term), so it is part
    of the head graph; the expert's own fit scores 93.4 against 94.1 PDMS on val scenes 0-149."""
    ego_status_scale: tuple[float, ...] = (1.0,) * 8
    history_scale: tuple[float, ...] = (1.0,) * 12
    """Divisors of ego_status [8] and history [12] before their encoders (1: the raw metres, m/s and
    radians, as ReCogDrive feeds them, and as every preset does today). EGO_MLP_INPUT_SCALE is the
    ego-status MLP's choice; with it one B22 head scored 84.2 against 81.4 raw on the selection val scenes,
    but the full six-head recipe at 3,000 steps scored lower than the raw default (models/default/experiments.md),
    so the tiny preset keeps 1."""

    def __post_init__(self) -> None:
        if self.target not in HEAD_TARGETS:
            raise ValueError(f"head.target must be one of {HEAD_TARGETS}, got {self.target!r}")
        if self.plan_fit not in PLAN_FITS:
            raise ValueError(f"head.plan_fit must be one of {PLAN_FITS}, got {self.plan_fit!r}")
        if self.prediction not in HEAD_PREDICTIONS:
            raise ValueError(f"head.prediction must be one of {HEAD_PREDICTIONS}, got {self.prediction!r}")
        if min(self.norm_range + self.residual_range + self.prior_residual_range) <= 0 or self.pose_interval_s <= 0:
            raise ValueError("head.norm_range, head.residual_range, head.prior_residual_range and "
                             "head.pose_interval_s must be positive")
        if not 0 <= self.start_noise_scale <= 1:
            raise ValueError(f"head.start_noise_scale must be in [0, 1], got {self.start_noise_scale}")
        if self.prior_hidden < 1 or self.road_readout_channels < 1:
            raise ValueError(f"head.prior_hidden and head.road_readout_channels must be positive, got "
                             f"{self.prior_hidden}, {self.road_readout_channels}")
        for name, n in (("ego_status_scale", self.ego_status_dim),
                        ("history_scale", self.history_frames * self.action_dim)):
            value = getattr(self, name)
            if len(value) != n or not min(value) > 0:
                raise ValueError(f"head.{name} must hold {n} positive divisors, got {value}")

    @property
    def target_box(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(min, range) of the normalised target: the residual box for "cv-residual", the prior's correction
        box for the two MLP priors, else the pose box."""
        if self.target == "cv-residual":
            return self.residual_min, self.residual_range
        if self.target in ("ego-mlp-residual", "road-mlp-residual"):
            return self.prior_residual_min, self.prior_residual_range
        return self.norm_min, self.norm_range


HEAD_TARGETS = ("absolute", "cv-residual", "ego-mlp-residual", "road-mlp-residual")
HEAD_PREDICTIONS = ("eps", "sample")
PLAN_FITS = ("none", "kinematic-cubic")
SCORER_EP_FORMS = ("logit", "ratio", "blend")


@dataclass(frozen=True)
class ScorerConfig:
    """DINOv2-style ViT scorer. Input RGB width x height (multiples of patch), ImageNet-normalised.

    The positional embedding has native_grid**2 patch rows and is bicubically interpolated once (hub
    rule, interpolate_offset) to the fixed input grid.
    """

    width: int
    height: int
    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: int = 4
    patch: int = 14
    native_grid: int = 37
    interpolate_offset: float = 0.1
    traj_hidden: int = 256
    head_hidden: int = 256
    eps: float = 1e-6
    ep_form: str = "logit"
    """How the EP component is read from its head (models/scorer.py, TrajectoryScorer). "logit": the sigmoid of
    the head's output, like every other component (the paper's scorer). "ratio": NAVSIM's own ratio,
    EP = min(1, p / ref), with p the plan's forward progress (its last pose's x, m) and ref the reference's
    progress that the head predicts as a correction to the plan's own start speed; the inputs (the image
    feature and the plan) and the modules are the same (models/default/experiments.md, "The scorer's EP
    as NAVSIM's ratio"). "blend": the mean of both readings, the logit one from the scorer's own EP head and
    the ratio one from a branch of its own (a second image encoder, trajectory MLP and EP head, taken from a
    ratio-form scorer by `awam blend`; models/scorer.py RatioEPBranch); the image feature is then both
    encoders' features side by side."""
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    def __post_init__(self) -> None:
        if self.ep_form not in SCORER_EP_FORMS:
            raise ValueError(f"scorer.ep_form must be one of {SCORER_EP_FORMS}, got {self.ep_form!r}")


@dataclass(frozen=True)
class NoiseConfig:
    """Fixed video-noise level of the single conditional forward.

    s_star is a 0-based index into the UniPC(shift 5) schedule of sampling_steps steps; timestep is the
    truncated integer the model sees there (40 steps: index 17 -> 870, sigma 0.870948; the 1-based reading
    of 17 would be index 16 -> 882). First-latent-frame tokens get t = 0, all others t = timestep.
    """

    s_star: int = 17
    sampling_steps: int = 40
    shift: float = 5.0
    num_train_timesteps: int = 1000
    index_base: int = 0
    timestep: float = 870.0
    sigma: float = 0.870948
    guidance: float = 5.0
    """Classifier-free guidance scale of the full video sampler (`awam imagine`, the bundle's video block):
    Wan2.2 TI2V-5B's sample_guide_scale 5.0. The tiny preset uses 1.0 (the conditional velocity alone; both
    passes still run): chosen on val scenes 0-15, where 1 / 2 / 3 / 5 gave 22.2 / 22.0 / 21.6 / 20.8 dB at 2 s."""


@dataclass(frozen=True)
class GammaConfig:
    """Q = 100 * prod(multiplicative) * sum(w_k * c_k) / sum(w_k)."""

    multiplicative: tuple[str, ...] = ("nc", "dac", "ddc")
    weighted: tuple[tuple[str, float], ...] = (("ep", 5.0), ("ttc", 5.0), ("comf", 2.0))


@dataclass(frozen=True)
class AWAMConfig:
    name: str
    backbone: BackboneConfig
    camera: CameraConfig
    image_encoder: ImageEncoderConfig
    text: TextConfig
    head: HeadConfig
    scorer: ScorerConfig
    exits: tuple[int, ...] = (5, 9, 15, 18, 22, 30)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    gamma: GammaConfig = field(default_factory=GammaConfig)
    caption_speed_bands_mps: tuple[float, float, float] = (0.5, 3.0, 8.0)
    caption_turn_threshold_m: float = 0.3
    caption_max_speed_mps: float = 40.0
    """Printed caption speeds are clipped here, so the captions form a finite table (runtime.text)."""

    def __post_init__(self) -> None:
        exits = tuple(self.exits)
        if not exits or list(exits) != sorted(set(exits)) or exits[0] < 1 or exits[-1] != self.backbone.num_layers:
            raise ValueError(f"exits must be strictly increasing 1-based block counts ending at "
                             f"{self.backbone.num_layers}, got {exits}")
        if self.backbone.in_dim != self.image_encoder.z_dim:
            raise ValueError("backbone.in_dim must equal image_encoder.z_dim")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict) -> "AWAMConfig":
        """Rebuild from `to_dict` output; unknown or missing fields raise ValueError naming them."""
        return _build(cls, data, "config")


def _build(cls, data, where: str):
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected an object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}")
    kwargs = {}
    for name, f in fields.items():
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ValueError(f"{where}: missing field '{name}'")
            continue
        value = data[name]
        sub = _NESTED.get((cls, name))
        if sub is not None:
            value = _build(sub, value, f"{where}.{name}")
        elif isinstance(value, list):
            value = _tuplify(value)
        kwargs[name] = value
    return cls(**kwargs)


def _tuplify(value):
    return tuple(_tuplify(v) if isinstance(v, list) else v for v in value)


_NESTED = {
    (AWAMConfig, "backbone"): BackboneConfig,
    (AWAMConfig, "camera"): CameraConfig,
    (AWAMConfig, "image_encoder"): ImageEncoderConfig,
    (AWAMConfig, "text"): TextConfig,
    (AWAMConfig, "head"): HeadConfig,
    (AWAMConfig, "scorer"): ScorerConfig,
    (AWAMConfig, "noise"): NoiseConfig,
    (AWAMConfig, "gamma"): GammaConfig,
}


SIM_NORM_MIN = (-2.0, -22.0, -1.8)
SIM_NORM_RANGE = (120.0, 44.0, 3.6)
"""Trajectory box of the tiny preset for the highway-env scenes (x -2 ... 118 m, y +-22 m, heading +-1.8 rad;
the scorer's input scaling). NAVSIM's box (x up to 65.2 m) clips 35 % of the seed-0 val experts, which reach
104 m at 26 m/s; a clipped expert scores 76.4 PDMS instead of 100 there."""


EGO_MLP_INPUT_SCALE = (1.0, 1.0, 1.0, 1.0, 10.0, 10.0, 3.0, 3.0) + (20.0, 5.0, 0.5) * 4
"""Per-feature divisors of (command one-hot, velocity_mps, acceleration_mps2, 4 x (x_m, y_m, heading_rad))."""


def tiny() -> AWAMConfig:
    """CPU-trainable preset: 30 blocks of width 128 on a 256x128 camera (96 video tokens)."""
    return AWAMConfig(
        name="tiny",
        backbone=BackboneConfig(dim=128, ffn_dim=384, num_heads=4, num_layers=30, in_dim=16, out_dim=16,
                                text_len=32, text_dim=64, freq_dim=64, rope_max_positions=64),
        camera=CameraConfig(width=256, height=128),
        image_encoder=ImageEncoderConfig(kind="tiny-conv", z_dim=16, channels=(16, 24, 32, 48)),
        text=TextConfig(kind="tiny-transformer", n_tokens=16, width=64, num_layers=2, num_heads=4),
        head=HeadConfig(width=64, num_layers=4, num_heads=4, mlp_hidden=128, dit_output_dim=64,
                        norm_min=SIM_NORM_MIN, norm_range=SIM_NORM_RANGE, target="cv-residual",
                        prediction="sample", plan_fit="kinematic-cubic"),
        scorer=ScorerConfig(width=224, height=112, embed_dim=96, depth=4, num_heads=3, native_grid=16,
                            traj_hidden=64, head_hidden=64),
        noise=NoiseConfig(guidance=1.0),
    )


def wan22_ti2v_5b() -> AWAMConfig:
    """The paper's model: Wan2.2-TI2V-5B backbone, ReCogDrive small heads, DINOv2-S/14 scorer at 832x480."""
    return AWAMConfig(
        name="wan2.2-ti2v-5b",
        backbone=BackboneConfig(dim=3072, ffn_dim=14336, num_heads=24, num_layers=30, in_dim=48, out_dim=48,
                                text_len=512, text_dim=4096, freq_dim=256, eps=1e-6),
        camera=CameraConfig(width=1280, height=704),
        image_encoder=ImageEncoderConfig(kind="wan2.2-vae", z_dim=48, channels=(160, 320, 640, 640),
                                         decoder_dim=256),
        text=TextConfig(kind="umt5-xxl", n_tokens=512),
        head=HeadConfig(),
        scorer=ScorerConfig(width=840, height=476),
    )


def wan22_real_width(num_layers: int = 30, exits: tuple[int, ...] = (5, 9, 15, 18, 22, 30), width: int = 1280,
                     height: int = 704, head: HeadConfig | None = None, scorer: ScorerConfig | None = None,
                     name: str = "wan2.2-ti2v-5b-standin") -> AWAMConfig:
    """The real DiT widths (dim 3072, ffn 14336, 24 heads, text 4096, z 48) with cheap local stand-ins for
    the Wan2.2 VAE (tiny-conv, z 48) and umT5 (tiny-transformer to 4096, its caption table encoded at
    export); depth, exits, camera size, head and scorer can be reduced (tests, the 352x640 run)."""
    real = wan22_ti2v_5b()
    return dataclasses.replace(
        real, name=name, backbone=dataclasses.replace(real.backbone, num_layers=num_layers),
        camera=CameraConfig(width=width, height=height), exits=tuple(exits),
        image_encoder=ImageEncoderConfig(kind="tiny-conv", z_dim=48, channels=(32, 64, 96, 128)),
        text=TextConfig(kind="tiny-transformer", n_tokens=16, width=64, num_layers=2, num_heads=4),
        head=head or real.head, scorer=scorer or real.scorer)


def tiny_road() -> AWAMConfig:
    """The tiny preset with the road-prior heads (models/default/experiments.md, "The road prior in a tenth of
    the box"): every head's prior is the ego-status MLP given a road readout of its own exit tokens
    (target "road-mlp-residual"), the DiT corrects it within a tenth of the constant-velocity residual box
    (x -4.2 ... 1.8 m, y +-2.5 m, heading +-0.18 rad), and DDIM starts at a quarter of the plan noise. Every
    other part is the tiny preset's, so a tiny world model carries over (`awam train --stage heads --preset
    tiny-road --init WORLD`)."""
    base = tiny()
    return dataclasses.replace(base, name="tiny-road", head=dataclasses.replace(
        base.head, target="road-mlp-residual", prior_residual_min=(-4.2, -2.5, -0.18),
        prior_residual_range=(6.0, 5.0, 0.36), start_noise_scale=0.25))


def tiny_road_ep_ratio() -> AWAMConfig:
    """tiny-road with the scorer's EP read as NAVSIM's ratio (scorer.ep_form "ratio"). The modules, and so
    the random-init base tensors of a seed, are tiny-road's: a tiny-road checkpoint's scorer refit can be
    written on this base."""
    base = tiny_road()
    return dataclasses.replace(base, name="tiny-road-ep-ratio",
                               scorer=dataclasses.replace(base.scorer, ep_form="ratio"))


def tiny_road_ep_blend() -> AWAMConfig:
    """tiny-road with the scorer's EP the mean of its logit reading and a ratio-form branch's (scorer.ep_form
    "blend"). The branch is built last, so every other random-init tensor of a seed is tiny-road's; its
    checkpoints are composed (`awam blend`), not trained."""
    base = tiny_road()
    return dataclasses.replace(base, name="tiny-road-ep-blend",
                               scorer=dataclasses.replace(base.scorer, ep_form="blend"))


PRESETS = {"tiny": tiny, "tiny-road": tiny_road, "tiny-road-ep-ratio": tiny_road_ep_ratio,
           "tiny-road-ep-blend": tiny_road_ep_blend,
           "wan2.2-ti2v-5b": wan22_ti2v_5b, "wan2.2-ti2v-5b-standin": wan22_real_width}


def preset(name: str) -> AWAMConfig:
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown preset '{name}'; known: {', '.join(PRESETS)}") from None
