"""A small synthetic bundle with the real layout, graph names and IO signatures (docs/bundle.md).

For tests of the runtime and its consumers on a machine without torch or before a model exists: every
graph is a few standard ONNX ops (built with onnx.helper) on seeded random weights, with the shapes the
config implies, so loading, validation, chaining, routing and tampering are exercised on real
onnxruntime sessions. The numbers mean nothing; each exit's head has its own weights, so Q differs by
exit; the text-context table holds seeded random rows for every caption of the config.
`write_fake_bundle(out_dir, config_dict, seed)` returns the bundle directory.
"""
from __future__ import annotations

import hashlib
import json
import os

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from runtime import manifest as manifest_schema
from runtime.text import all_captions
from runtime.text_table import FILE as TEXT_FILE, encode_npy

OPSET = 18
_F = TensorProto.FLOAT


def _sizes(config: dict) -> dict:
    cam, bb = config["camera"], config["backbone"]
    latent_frames = 1 + (cam["num_frames"] - 1) // cam["vae_stride"][0]
    h, w = cam["height"] // cam["vae_stride"][1], cam["width"] // cam["vae_stride"][2]
    pt, ph, pw = bb["patch_size"]
    return {
        "z": config["image_encoder"]["z_dim"], "F": latent_frames, "h": h, "w": w,
        "L": (latent_frames // pt) * (h // ph) * (w // pw), "patch": pt * ph * pw, "D": bb["dim"],
        "T": bb["text_len"], "text_dim": bb["text_dim"], "n": config["text"]["n_tokens"],
        "Hc": cam["height"], "Wc": cam["width"], "Hs": config["scorer"]["height"],
        "Ws": config["scorer"]["width"], "Fs": config["scorer"]["embed_dim"],
        "steps": len(config["head"]["ddim_timesteps"]),
    }


def _vi(name, shape, elem=_F):
    return helper.make_tensor_value_info(name, elem, shape)


def _init(name, array):
    return numpy_helper.from_array(np.ascontiguousarray(array), name)


def _model(name, nodes, inputs, outputs, inits) -> onnx.ModelProto:
    graph = helper.make_graph(nodes, name, inputs, outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="fake_bundle")
    model.ir_version = 9
    onnx.checker.check_model(model)
    return model


def build_graphs(config: dict, seed: int = 0) -> dict[str, onnx.ModelProto]:
    """Graph name -> ModelProto for the bundle layout of `config` (an AWAMConfig.to_dict())."""
    s = _sizes(config)
    rng = np.random.default_rng(seed)

    def w(*shape, scale=0.2):
        return (rng.standard_normal(shape) * scale).astype(np.float32)

    i64 = lambda values: np.asarray(values, dtype=np.int64)  # noqa: E731
    graphs: dict[str, onnx.ModelProto] = {}
    k = s["Hc"] // s["h"]
    graphs["image_encoder"] = _model("image_encoder", [
        helper.make_node("AveragePool", ["image"], ["pooled"], kernel_shape=[k, k], strides=[k, k]),
        helper.make_node("Conv", ["pooled", "w_conv"], ["conv"]),
        helper.make_node("Unsqueeze", ["conv", "axis2"], ["latent"]),
    ], [_vi("image", [1, 3, s["Hc"], s["Wc"]])], [_vi("latent", [1, s["z"], 1, s["h"], s["w"]])],
        [_init("w_conv", w(s["z"], 3, 1, 1, scale=1.0)), _init("axis2", i64([2]))])

    graphs["prologue"] = _model("prologue", [
        helper.make_node("Unsqueeze", ["video_noise", "axis0"], ["noise5"]),
        helper.make_node("Concat", ["latent", "noise5"], ["video"], axis=2),
        helper.make_node("Reshape", ["video", "tok_shape"], ["tok"]),
        helper.make_node("MatMul", ["tok", "w_patch"], ["hidden"]),
        helper.make_node("Identity", ["e0_const"], ["e0"]),
        helper.make_node("MatMul", ["text_context", "w_ctx"], ["ctx_n"]),
        helper.make_node("Pad", ["ctx_n", "ctx_pads"], ["context"]),
    ], [_vi("latent", [1, s["z"], 1, s["h"], s["w"]]), _vi("video_noise", [s["z"], s["F"] - 1, s["h"], s["w"]]),
        _vi("text_context", [1, s["n"], s["text_dim"]])],
        [_vi("hidden", [1, s["L"], s["D"]]), _vi("e0", [2, 6, s["D"]]), _vi("context", [1, s["T"], s["D"]])],
        [_init("axis0", i64([0])), _init("tok_shape", i64([1, s["L"], s["z"] * s["patch"]])),
         _init("w_patch", w(s["z"] * s["patch"], s["D"])), _init("e0_const", w(2, 6, s["D"])),
         _init("w_ctx", w(s["text_dim"], s["D"])), _init("ctx_pads", i64([0, 0, 0, 0, s["T"] - s["n"], 0]))])

    previous = 0
    for b in config["exits"]:
        name = manifest_schema.segment_name(previous, b)
        graphs[name] = _model(name, [
            helper.make_node("MatMul", ["hidden", "w_seg"], ["mixed"]),
            helper.make_node("ReduceMean", ["context", "axis1"], ["ctx_mean"], keepdims=1),
            helper.make_node("ReduceMean", ["e0", "axes01"], ["e0_mean"], keepdims=1),
            helper.make_node("Add", ["mixed", "ctx_mean"], ["a1"]),
            helper.make_node("Add", ["a1", "e0_mean"], ["a2"]),
            helper.make_node("Tanh", ["a2"], ["t"]),
            helper.make_node("Mul", ["t", "gain"], ["delta"]),
            helper.make_node("Add", ["hidden", "delta"], ["hidden_out"]),
        ], [_vi("hidden", [1, s["L"], s["D"]]), _vi("e0", [2, 6, s["D"]]), _vi("context", [1, s["T"], s["D"]])],
            [_vi("hidden_out", [1, s["L"], s["D"]])],
            [_init("w_seg", w(s["D"], s["D"], scale=1.0 / np.sqrt(s["D"]))), _init("axis1", i64([1])),
             _init("axes01", i64([0, 1])), _init("gain", np.float32([0.5]))])
        name = manifest_schema.head_name(b)
        graphs[name] = _model(name, [
            helper.make_node("ReduceMean", ["hidden", "axis1"], ["pooled"], keepdims=0),
            helper.make_node("MatMul", ["pooled", "w_h"], ["p1"]),
            helper.make_node("MatMul", ["ego_status", "w_e"], ["p2"]),
            helper.make_node("MatMul", ["history", "w_hist"], ["p3"]),
            helper.make_node("Reshape", ["noise_init", "flat"], ["n0"]),
            helper.make_node("ReduceSum", ["noise_steps", "axis1"], ["ns"], keepdims=0),
            helper.make_node("Reshape", ["ns", "flat"], ["n1"]),
            helper.make_node("Mul", ["n1", "step_gain"], ["n1s"]),
            helper.make_node("Sum", ["p1", "p2", "p3", "n0", "n1s"], ["raw"]),
            helper.make_node("Reshape", ["raw", "traj_shape"], ["trajectory"]),
        ], [_vi("hidden", [1, s["L"], s["D"]]), _vi("ego_status", [1, 8]), _vi("history", [1, 12]),
            _vi("noise_init", [1, 8, 3]), _vi("noise_steps", [1, s["steps"], 8, 3])],
            [_vi("trajectory", [1, 8, 3])],
            [_init("axis1", i64([1])), _init("w_h", w(s["D"], 24, scale=1.0)), _init("w_e", w(8, 24)),
             _init("w_hist", w(12, 24)), _init("flat", i64([1, 24])), _init("step_gain", np.float32([0.01])),
             _init("traj_shape", i64([1, 8, 3]))])
        previous = b

    graphs["scorer_image"] = _model("scorer_image", [
        helper.make_node("ReduceMean", ["image", "axes23"], ["pooled"], keepdims=0),
        helper.make_node("MatMul", ["pooled", "w_img"], ["image_feature"]),
    ], [_vi("image", [1, 3, s["Hs"], s["Ws"]])], [_vi("image_feature", [1, s["Fs"]])],
        [_init("axes23", i64([2, 3])), _init("w_img", w(3, s["Fs"], scale=1.0))])
    graphs["scorer_traj"] = _model("scorer_traj", [
        helper.make_node("Reshape", ["trajectories", "flat"], ["flat_traj"]),
        helper.make_node("MatMul", ["flat_traj", "w_traj"], ["a"]),
        helper.make_node("MatMul", ["image_feature", "w_feat"], ["b"]),
        helper.make_node("Sum", ["a", "b", "bias"], ["logits"]),
        helper.make_node("Sigmoid", ["logits"], ["components"]),
    ], [_vi("image_feature", [1, s["Fs"]]), _vi("trajectories", ["N", 8, 3])], [_vi("components", ["N", 6])],
        [_init("flat", i64([-1, 24])), _init("w_traj", w(24, 6, scale=0.05)), _init("w_feat", w(s["Fs"], 6, scale=0.05)),
         _init("bias", np.full(6, 2.0, dtype=np.float32))])
    return graphs


def _io(values) -> list[dict]:
    out = []
    for v in values:
        dims = [d.dim_value if d.HasField("dim_value") else d.dim_param for d in v.type.tensor_type.shape.dim]
        dtype = onnx.helper.tensor_dtype_to_np_dtype(v.type.tensor_type.elem_type).name
        out.append({"name": v.name, "shape": dims, "dtype": dtype})
    return out


def file_entry(root: str, rel: str) -> dict:
    with open(os.path.join(root, rel), "rb") as handle:
        raw = handle.read()
    return {"file": rel, "sha256": hashlib.sha256(raw).hexdigest(), "size": len(raw)}


def write_manifest(root: str, manifest: dict) -> dict:
    """Sign `manifest` (manifest_sha256) and write it as BUNDLE/manifest.json; returns the signed dict."""
    signed = manifest_schema.sign(manifest)
    with open(os.path.join(root, "manifest.json"), "w", encoding="utf-8") as handle:
        json.dump(signed, handle, indent=1, sort_keys=True)
    return signed


def write_fake_text_contexts(out_dir: str, config: dict, seed: int = 0) -> dict:
    """text/contexts.npy with seeded rows for every caption (min(n, 12) rows each, the last one zero);
    returns the manifest's text block."""
    s = _sizes(config)
    captions = all_captions(config)
    rng = np.random.default_rng([seed, 7])
    contexts = rng.standard_normal((len(captions), min(s["n"], 12), s["text_dim"])).astype(np.float32)
    contexts[:, -1] = 0.0
    os.makedirs(os.path.join(out_dir, os.path.dirname(TEXT_FILE)), exist_ok=True)
    with open(os.path.join(out_dir, TEXT_FILE), "wb") as handle:
        handle.write(encode_npy(contexts))
    entry = file_entry(out_dir, TEXT_FILE)
    entry.update(format=manifest_schema.TEXT_CONTEXTS_FORMAT, version=manifest_schema.TEXT_CONTEXTS_VERSION,
                 dtype="float32", shape=list(contexts.shape), captions=captions)
    return {"n_tokens": s["n"], "tokenizer": "awam-words-v1", "encoder": "fake",
            "caption": {"speed_bands_mps": list(config["caption_speed_bands_mps"]),
                        "turn_threshold_m": config["caption_turn_threshold_m"],
                        "max_speed_mps": config.get("caption_max_speed_mps", 40.0)},
            "contexts": entry}


def write_fake_bundle(out_dir: str, config: dict, seed: int = 0, *, external_data: tuple[str, ...] = (),
                      eta: float = 50.0) -> str:
    """Write a bundle for `config` to out_dir (created); graphs named in `external_data` keep their
    initializers in graphs/<name>.onnx.data. Returns out_dir."""
    os.makedirs(os.path.join(out_dir, "graphs"), exist_ok=True)
    entries = {}
    for name, model in build_graphs(config, seed).items():
        rel = f"graphs/{name}.onnx"
        path = os.path.join(out_dir, rel)
        if name in external_data:
            onnx.save_model(model, path, save_as_external_data=True, all_tensors_to_one_file=True,
                            location=f"{name}.onnx.data", size_threshold=1024)
        else:
            onnx.save_model(model, path)
        entry = file_entry(out_dir, rel)
        entry["external_data"] = [file_entry(out_dir, rel + ".data")] if name in external_data else []
        entry["inputs"], entry["outputs"] = _io(model.graph.input), _io(model.graph.output)
        entry["tolerance"] = {"atol": 1e-5, "rtol": 1e-4}
        entries[name] = entry
    scorer = config["scorer"]
    manifest = {
        "schema_version": manifest_schema.SCHEMA_VERSION,
        "format": manifest_schema.FORMAT,
        "model": {"config": config, "source": f"fake-bundle seed {seed}"},
        "exits": list(config["exits"]),
        "video_noise": {k: config["noise"][k] for k in ("s_star", "index_base", "sampling_steps", "timestep",
                                                         "sigma")},
        "eta": {"value": float(eta), "provenance": {"source": "default"}},
        "gamma": {"multiplicative": list(config["gamma"]["multiplicative"]),
                  "weighted": [list(p) for p in config["gamma"]["weighted"]]},
        "preprocessing": {
            "backbone": {"width": config["camera"]["width"], "height": config["camera"]["height"], "color": "RGB",
                         "scale": "x/127.5-1", "interpolation": "area"},
            "scorer": {"width": scorer["width"], "height": scorer["height"], "color": "RGB",
                       "mean": list(scorer["mean"]), "std": list(scorer["std"]), "interpolation": "area"},
        },
        "text": write_fake_text_contexts(out_dir, config, seed),
        "graphs": entries,
        "opset": OPSET,
        "producer": {"onnx": onnx.__version__, "adaptive_wam": "fake_bundle"},
        "noise_policy": {"generator": "numpy.random.default_rng(seed)", "order": "docs/contracts.md"},
        "latency_profile": None,
    }
    write_manifest(out_dir, json.loads(json.dumps(manifest)))
    return out_dir


def write_fake_fixtures(root: str, seed: int = 0) -> dict:
    """Fixtures in the layout runtime.fixtures_check reads, recorded with onnxruntime itself (the fake
    bundle has no PyTorch model): one .npz per graph and plan cases in every mode. Returns the index."""
    import onnxruntime as ort

    from runtime.bundle import load_bundle
    from runtime.planner import Runtime, command_one_hot

    bundle = load_bundle(root)
    os.makedirs(os.path.join(root, "fixtures"), exist_ok=True)
    rng = np.random.default_rng(seed)
    index = {"format": "adaptive-wam-fixtures", "version": 1, "graphs": {}, "plans": []}
    for name, spec in bundle.graphs.items():
        feeds = {}
        for t in spec.inputs:
            shape = [d if isinstance(d, int) else 2 for d in t.shape]
            feeds[t.name] = (rng.integers(0, 20, shape) if t.dtype == "int64" else rng.standard_normal(shape)) \
                .astype(t.dtype)
        session = ort.InferenceSession(spec.file.path, providers=["CPUExecutionProvider"])
        outputs = session.run([t.name for t in spec.outputs], feeds)
        rel = f"fixtures/graph_{name}.npz"
        np.savez(os.path.join(root, rel), **{f"in/{k}": v for k, v in feeds.items()},
                 **{f"out/{t.name}": v for t, v in zip(spec.outputs, outputs)})
        index["graphs"][name] = rel
    runtime = Runtime(bundle)
    image = rng.integers(0, 256, (90, 160, 3), dtype=np.uint8)
    history = np.zeros((4, 7), dtype=np.float32)
    history[:, 0], history[:, 3] = [-7.5, -5.0, -2.5, 0.0], 5.0
    command = command_one_hot("straight")
    cases = [("adaptive", 0.0, None), ("adaptive", bundle.eta, None), ("adaptive", 101.0, None), ("full", None, None),
             ("trace", None, None)] + [("fixed", None, b) for b in bundle.exits]
    for i, (mode, eta, exit_block) in enumerate(cases):
        result = runtime.plan(image, history, command, seed=seed, mode=mode, eta=eta, exit=exit_block)
        rel = f"fixtures/plan_{i}.npz"
        np.savez(os.path.join(root, rel), image=image, ego_history=history, command=command,
                 trajectory=result.trajectory, exit_block=np.int64(result.exit_block),
                 selected_exit=np.int64(result.selected_exit),
                 attempt_exits=np.array([a.exit for a in result.attempts], dtype=np.int64),
                 attempt_q=np.array([a.q for a in result.attempts], dtype=np.float64),
                 attempt_components=np.stack([a.components for a in result.attempts]),
                 attempt_trajectories=np.stack([a.trajectory for a in result.attempts]))
        index["plans"].append({"name": f"{mode}" + (f" eta={eta:g}" if eta is not None else "")
                               + (f" exit={exit_block}" if exit_block else ""),
                               "file": rel, "mode": mode, "eta": eta, "exit": exit_block, "seed": seed})
    with open(os.path.join(root, "fixtures", "index.json"), "w", encoding="utf-8") as handle:
        json.dump(index, handle, indent=1)
    return index
