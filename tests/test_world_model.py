"""The tiny world model: autoencoder interface, flow-matching maths, CFG, the video sampler in PyTorch vs
the runtime's video graphs, and resumable pre-training (issue 9)."""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.usefixtures("torch_one_thread")

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "scenes" / "fixtures"


def smooth_frames(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (n, 8, 16, 3)).astype(np.uint8)
    return np.repeat(np.repeat(coarse, 16, axis=1), 16, axis=2)


def test_autoencoder_round_trip_shapes_and_measured_latent_normalisation():
    from models.autoencoder import measure_latent_stats, raw_latent, set_latent_stats, to_model_input
    from models.config import tiny
    from models.image_encoder import TinyImageEncoder

    cfg = tiny()
    torch.manual_seed(0)
    encoder = TinyImageEncoder(cfg.image_encoder, cfg.camera).eval()
    frames = smooth_frames(6)
    set_latent_stats(encoder, *measure_latent_stats(encoder, frames, chunk=4))  # two chunks
    x = to_model_input(frames)
    with torch.no_grad():
        z = encoder.encode(x)
        assert z.shape == (6, cfg.image_encoder.z_dim, 1, 128 // 16, 256 // 16)
        # normalised with the statistics measured on these very frames: per channel mean 0, std 1
        per_channel = z[:, :, 0].transpose(0, 1).reshape(cfg.image_encoder.z_dim, -1).double()
        assert per_channel.mean(dim=1).abs().max() < 1e-4
        assert (per_channel.std(dim=1, unbiased=False) - 1).abs().max() < 1e-3
        image = encoder.decode(z)
        assert image.shape == (6, 3, 1, 128, 256)
        # decode undoes the normalisation: it equals the decoder applied to the raw latent mu
        torch.testing.assert_close(image[:, :, 0], encoder.decoder(raw_latent(encoder, x)), atol=1e-5, rtol=1e-5)


def test_sigma_schedule_and_training_sigmas_match_the_hand_computation():
    from models.config import NoiseConfig
    from models.flow_matching import sampling_schedule, training_schedule

    noise = NoiseConfig()
    timesteps, sigmas = sampling_schedule(noise)
    assert len(timesteps) == 40 and len(sigmas) == 41 and sigmas[-1] == 0
    for i in (0, 17, 39):
        linear = 0.999 - i * 0.999 / 40  # linspace(sigma_max = 1 - 1/1000, 0, 41)[i]
        shifted = 5 * linear / (1 + 4 * linear)
        assert int(timesteps[i]) == int(shifted * 1000)
        assert float(sigmas[i]) == pytest.approx(shifted, abs=1e-6)
    assert int(timesteps[noise.s_star]) == 870 and float(sigmas[noise.s_star]) == pytest.approx(0.870948, abs=1e-6)
    train_t, train_s = training_schedule(noise)
    assert len(train_s) == 1000
    i = 500
    linear = 0.999 - i * 0.999 / 1000
    assert float(train_s[i]) == pytest.approx(5 * linear / (1 + 4 * linear), abs=1e-6)
    assert int(train_t[i]) == int(5 * linear / (1 + 4 * linear) * 1000)


def test_flow_matching_target_is_eps_minus_x0_and_an_exact_velocity_euler_step_lands_on_x0():
    from models.flow_matching import euler_step, noised

    x0 = torch.tensor([[1.0, 2.0], [0.0, -4.0]])
    eps = torch.tensor([[0.5, -1.0], [2.0, 0.0]])
    sigma = torch.tensor([0.25, 0.5])
    x, target = noised(x0, eps, sigma)
    torch.testing.assert_close(x, torch.tensor([[0.875, 1.25], [1.0, -2.0]]))
    torch.testing.assert_close(target, torch.tensor([[-0.5, -3.0], [2.0, 4.0]]))
    torch.testing.assert_close(euler_step(x[:1], target[:1], 0.25, 0.0), x0[:1])


def test_cfg_combination_is_uncond_plus_scale_times_difference_in_torch_and_runtime():
    from models.flow_matching import cfg_combine
    from runtime.video import cfg_combine as runtime_cfg

    cond, uncond = torch.tensor([3.0, -1.0]), torch.tensor([1.0, 1.0])
    torch.testing.assert_close(cfg_combine(cond, uncond, 5.0), torch.tensor([11.0, -9.0]))
    torch.testing.assert_close(cfg_combine(cond, uncond, 1.0), cond)
    torch.testing.assert_close(cfg_combine(cond, uncond, 0.0), uncond)
    np.testing.assert_array_equal(runtime_cfg(cond.numpy(), uncond.numpy(), 5.0), np.array([11.0, -9.0], np.float32))


def test_per_sample_timesteps_give_each_row_what_a_batch_of_one_gets():
    from models.checkpoint import random_init_model

    model = random_init_model("tiny", 0)
    g = torch.Generator().manual_seed(1)
    latent = torch.randn(2, 16, 3, 8, 16, generator=g)
    context = torch.randn(2, 5, 64, generator=g)
    with torch.no_grad():
        both = model.backbone(latent, torch.tensor([870.0, 113.0]), context)
        for row, t in ((0, 870.0), (1, 113.0)):
            torch.testing.assert_close(both[row:row + 1], model.backbone(latent[row:row + 1], t, context[row:row + 1]),
                                       atol=1e-5, rtol=1e-5)


def _with_live_video_head(tiny_bundle: Path, model, tmp_path: Path) -> Path:
    """A copy of the random-init bundle whose video_head graph is re-exported from `model` after giving its
    (zero-initialised) output Linear random weights, so that a sampler step actually moves the latent and
    every segment's output reaches the velocity; the manifest entry is updated and re-signed."""
    import json
    import shutil

    from export.graphs import VideoHeadGraph
    from export.onnx_export import export_graph, file_sha256, file_size
    from runtime.manifest import sign

    with torch.no_grad():
        weight = model.backbone.head.head.weight
        weight.copy_(torch.randn(weight.shape, generator=torch.Generator().manual_seed(5)) * 0.05)
    bundle = tmp_path / "B"
    shutil.copytree(tiny_bundle, bundle)
    dim = model.cfg.backbone.dim
    path = bundle / "graphs" / "video_head.onnx"
    export_graph(VideoHeadGraph(model), {"hidden": torch.zeros(1, 96, dim), "e": torch.zeros(2, dim)},
                 ["velocity"], path)
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["graphs"]["video_head"].update(sha256=file_sha256(path), size=file_size(path))
    manifest.pop("optimized", None)  # the saved optimized copies are of the old graph (a stale copy is refused)
    (bundle / "manifest.json").write_text(json.dumps(sign(manifest), indent=1, sort_keys=True))
    return bundle


def test_one_sampler_step_in_pytorch_equals_one_step_of_the_runtime_video_graphs(tiny_bundle, tmp_path):
    from export.reference import frame_inputs, random_frame
    from models.checkpoint import random_init_model
    from models.imagine import sampler_step
    from runtime.bundle import load_bundle
    from runtime.planner import Runtime
    from runtime.video import VideoGenerator

    model = random_init_model("tiny", 0)
    bundle = _with_live_video_head(tiny_bundle, model, tmp_path)
    generator = VideoGenerator(Runtime(load_bundle(bundle, allow_unsigned=True), intra_op_threads=1))
    frame = random_frame(model.cfg, 7)
    x = frame_inputs(model.cfg, frame)
    cond, _ = generator.prepare(frame.image, frame.ego_history)
    noise = x["video_noise"]
    with torch.no_grad():
        z0 = model.image_encoder.encode(torch.from_numpy(x["backbone_image"]))
        cond_t = model.text_encoder(torch.from_numpy(x["token_ids"]))
    np.testing.assert_allclose(cond, cond_t.numpy(), atol=1e-4)
    for i in (0, 17):
        ours = generator.step(noise, cond, i)
        ref = sampler_step(model, z0, torch.from_numpy(noise)[None], cond_t, torch.zeros_like(cond_t),
                           float(generator.timesteps[i]), float(generator.sigmas[i]), float(generator.sigmas[i + 1]),
                           generator.guidance)[0].numpy()
        np.testing.assert_allclose(ours, ref, atol=2e-4, rtol=1e-4)
        assert np.abs(ours - noise).max() > 1e-3  # the step moved the latent
    with torch.no_grad():
        decoded = model.image_encoder.decode(torch.from_numpy(noise)[None, :, :1])[0, :, 0]
    ref_frame = np.round((decoded.clamp(-1, 1).numpy() + 1) * 127.5).astype(np.uint8).transpose(1, 2, 0)
    assert np.abs(generator.decode(noise)[0].astype(int) - ref_frame).max() <= 1


def test_awam_imagine_on_a_video_bundle_writes_the_strip_and_prints_psnr(tiny_bundle, tmp_path):
    out = tmp_path / "strip.png"
    proc = subprocess.run([sys.executable, "-m", "awam", "imagine", str(tiny_bundle), "--scene",
                           str(FIXTURES / "fixtures-000003.npz"), "--out", str(out), "--json", "--allow-unsigned"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    import json

    report = json.loads(proc.stdout)
    assert [f["t_s"] for f in report["frames"]] == [2.0, 4.0] and report["backend"] == "onnxruntime"
    assert all(math.isfinite(f["copy_current_psnr_db"]) for f in report["frames"])
    import cv2

    strip = cv2.imread(str(out))
    assert strip.shape[1] == 3 * 256 and strip.shape[0] > 2 * 128


def _fixture_data(model, n: int = 4):
    from models.video_train import caption_tokens, encode_scenes, video_frames
    from scenes.io import load_scene, scene_paths

    scenes = [load_scene(p) for p in scene_paths(FIXTURES)[:n]]
    return encode_scenes(model, np.stack([video_frames(s) for s in scenes]),
                         np.stack([caption_tokens(model, s) for s in scenes]))


def test_video_training_resumed_from_its_state_gives_the_weights_of_an_uninterrupted_run(tmp_path):
    from models.checkpoint import random_init_model
    from models.train_state import state_path
    from models.video_train import VideoConfig, train_video, trainable_parameters

    cfg = VideoConfig(steps=4, batch=2, warmup_steps=2, caption_dropout=0.5, seed=3)

    def fresh():
        return random_init_model("tiny", 0)

    model = fresh()
    data = _fixture_data(model)
    straight = fresh()
    log_a, done = train_video(straight, data, cfg, show_progress=False)
    assert done == 4
    state = state_path(tmp_path / "v.safetensors")
    resumed = fresh()
    _, done = train_video(resumed, data, cfg, state_file=state, save_every=1, stop_after=2, show_progress=False)
    assert done == 2 and state.is_file()
    resumed = fresh()  # a new process: only the resume point carries the progress
    log_b, done = train_video(resumed, data, cfg, state_file=state, save_every=1, show_progress=False)
    assert done == 4
    a, b = trainable_parameters(straight), trainable_parameters(resumed)
    assert not torch.equal(a["backbone.head.head.weight"], fresh().state_dict()["backbone.head.head.weight"])
    for name in a:
        assert torch.equal(a[name], b[name]), name
    assert log_a[-1]["step"] == log_b[-1]["step"] == 4


def test_resume_point_of_another_config_is_refused(tmp_path):
    from models.autoencoder import AutoencoderConfig, train_autoencoder
    from models.checkpoint import random_init_model
    from models.train_state import TrainStateError, state_path

    frames = smooth_frames(4)
    state = state_path(tmp_path / "ae.safetensors")
    train_autoencoder(random_init_model("tiny", 0), frames, AutoencoderConfig(steps=2, batch=2, seed=0),
                      state_file=state, stop_after=1, show_progress=False)
    with pytest.raises(TrainStateError, match="another config"):
        train_autoencoder(random_init_model("tiny", 0), frames, AutoencoderConfig(steps=2, batch=2, seed=1),
                          state_file=state, show_progress=False)


def test_decoder_only_fine_tune_trains_the_decoder_and_keeps_encoder_and_latent_statistics():
    from models.autoencoder import AutoencoderConfig, train_autoencoder
    from models.checkpoint import random_init_model

    model = random_init_model("tiny", 0)
    before = {k: v.clone() for k, v in model.image_encoder.state_dict().items()}
    log, done = train_autoencoder(model, smooth_frames(4), AutoencoderConfig(steps=3, batch=2, decoder_only=True,
                                                                             latent_noise=0.3, warmup_steps=1),
                                  show_progress=False)
    assert done == 3 and "mse" in log[-1]
    after = model.image_encoder.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("decoder.") for k in changed), sorted(changed)
    assert torch.equal(after["latent_mean"], before["latent_mean"]) and torch.equal(after["latent_std"], before["latent_std"])


def test_latent_noise_without_decoder_only_is_refused():
    from models.autoencoder import AutoencoderConfig

    with pytest.raises(ValueError, match="decoder_only"):
        AutoencoderConfig(latent_noise=0.3)


@pytest.mark.parametrize("flags", [["--decoder-only"], ["--init", "models/default/tiny-default.safetensors"]])
def test_autoencoder_stage_takes_init_only_with_decoder_only(tmp_path, flags):
    proc = subprocess.run([sys.executable, "-m", "awam", "train", "--stage", "autoencoder", *flags,
                           "--scenes", str(FIXTURES), "--val", str(FIXTURES), "--out", str(tmp_path / "d.safetensors")],
                          capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 2, proc.stderr
    assert "--decoder-only" in proc.stderr and "Traceback" not in proc.stderr


def test_decoder_only_stage_writes_the_init_model_with_a_new_decoder(tmp_path):
    from models.checkpoint import load_checkpoint

    init = ROOT / "models" / "default" / "tiny-default.safetensors"
    out = tmp_path / "dec.safetensors"
    proc = subprocess.run([sys.executable, "-m", "awam", "train", "--stage", "autoencoder", "--init", str(init),
                           "--decoder-only", "--latent-noise", "0.3", "--steps", "2", "--batch", "2",
                           "--scenes", str(FIXTURES), "--max-scenes", "2", "--val", str(FIXTURES), "--val-from", "2",
                           "--max-val", "1", "--imagine-val", "1", "--guidance", "1", "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    a, b = load_checkpoint(init).state_dict(), load_checkpoint(out).state_dict()
    changed = {k for k in a if not torch.equal(a[k], b[k])}
    assert changed and all(k.startswith("image_encoder.decoder.") for k in changed), sorted(changed)[:5]
    import json
    record = json.loads((tmp_path / "dec.json").read_text())[-1]
    imagine = record["val_metrics"]["imagine"]
    assert record["train_config"]["decoder_only"] and imagine["guidance"] == 1.0
    # the copy baseline is scored against the frames at 2 s and 4 s, not the next 0.5 s frames the
    # autoencoder stage trains on
    from models.video_train import video_frames
    from runtime.video import psnr
    from scenes.io import load_scene, scene_paths

    scene = load_scene(scene_paths(FIXTURES)[2])
    truth = video_frames(scene)
    for k, key in enumerate(("2s", "4s")):
        assert imagine[key]["copy_current_psnr_db"] == round(psnr(scene.camera, truth[k + 1]), 3)


def test_video_stage_continues_a_trained_planners_world_model_and_keeps_the_rest(tmp_path):
    """--stage video from a checkpoint that also carries heads and a scorer: the overlay it writes keeps them
    (it used to refuse to save after the whole run, the heads differing from the base)."""
    from models.checkpoint import load_checkpoint

    init = ROOT / "models" / "default" / "tiny-default.safetensors"
    out = tmp_path / "world.safetensors"
    proc = subprocess.run([sys.executable, "-m", "awam", "train", "--stage", "video", "--init", str(init),
                           "--steps", "2", "--batch", "2", "--scenes", str(FIXTURES), "--max-scenes", "2",
                           "--val", str(FIXTURES), "--val-from", "2", "--max-val", "1", "--imagine-val", "1",
                           "--out", str(out)], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "heads, scorer of --init carried on unchanged" in proc.stdout
    a, b = load_checkpoint(init).state_dict(), load_checkpoint(out).state_dict()
    changed = {k for k in a if not torch.equal(a[k], b[k])}
    assert any(k.startswith("backbone.blocks.") for k in changed)
    assert all(k.startswith(("backbone.", "text_encoder.")) for k in changed), sorted(changed)[:5]


def test_the_video_block_carries_the_model_configs_guidance():
    from export.bundle_writer import video_block
    from models.config import tiny, wan22_ti2v_5b

    assert video_block(wan22_ti2v_5b())["guidance"] == 5.0  # Wan2.2 TI2V-5B's sample_guide_scale
    assert video_block(tiny())["guidance"] == tiny().noise.guidance == 1.0
