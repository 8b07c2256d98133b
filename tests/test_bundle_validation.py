"""A tampered bundle is refused by runtime.bundle.load_bundle, each time with a message naming the problem.

Real files: a fake bundle with the real layout (runtime.fake_bundle) is written once, copied per test and
tampered with on disk; re-signing (hash and manifest_sha256) isolates the one check under test.
"""
from __future__ import annotations

import json
import os
import shutil

import onnx
import pytest
from onnx import TensorProto, helper

from models.config import tiny
from runtime.bundle import BundleError, load_bundle
from runtime.fake_bundle import file_entry, write_fake_bundle, write_manifest

EXTERNAL = "segment_0_5"


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("pristine") / "bundle")
    write_fake_bundle(root, tiny().to_dict(), seed=0, external_data=(EXTERNAL,))
    return root


@pytest.fixture
def bundle(pristine, tmp_path):
    root = str(tmp_path / "bundle")
    shutil.copytree(pristine, root)
    return root


def manifest_of(root):
    with open(os.path.join(root, "manifest.json")) as handle:
        return json.load(handle)


def edit_manifest(root, edit):
    data = manifest_of(root)
    edit(data)
    write_manifest(root, data)


def rehash_graph(root, name):
    """Re-record graph `name`'s file hash/size in the manifest after an edit of the .onnx file."""
    def edit(data):
        entry = data["graphs"][name]
        entry.update(file_entry(root, entry["file"]))
    edit_manifest(root, edit)


def refused(root, *fragments):
    with pytest.raises(BundleError) as info:
        load_bundle(root, allow_unsigned=True)
    message = str(info.value)
    for fragment in fragments:
        assert fragment in message, message
    return message


def test_pristine_bundle_loads(bundle):
    loaded = load_bundle(bundle, allow_unsigned=True)
    assert loaded.exits == tuple(tiny().exits)
    assert loaded.graphs[EXTERNAL].external_data[0].rel == f"graphs/{EXTERNAL}.onnx.data"


def test_changed_byte_in_graph(bundle):
    path = os.path.join(bundle, "graphs", "head_9.onnx")
    raw = bytearray(open(path, "rb").read())
    raw[len(raw) // 2] ^= 0x01
    open(path, "wb").write(bytes(raw))
    refused(bundle, "graphs/head_9.onnx", "sha256", "file changed")


def test_changed_byte_in_external_data(bundle):
    path = os.path.join(bundle, "graphs", f"{EXTERNAL}.onnx.data")
    raw = bytearray(open(path, "rb").read())
    raw[7] ^= 0x80
    open(path, "wb").write(bytes(raw))
    refused(bundle, f"graphs/{EXTERNAL}.onnx.data", "sha256")


def test_missing_graph_file(bundle):
    os.remove(os.path.join(bundle, "graphs", "scorer_traj.onnx"))
    refused(bundle, "graphs/scorer_traj.onnx", "does not exist")


def test_graph_missing_from_manifest(bundle):
    edit_manifest(bundle, lambda d: d["graphs"].pop("head_15"))
    refused(bundle, "manifest.json", "graphs.head_15", "missing")


@pytest.mark.parametrize("rel, reason", [("../outside.onnx", "'..' component"), ("/etc/passwd", "absolute"),
                                         ("graphs/../../x.onnx", "'..' component")])
def test_manifest_path_escaping(bundle, rel, reason):
    edit_manifest(bundle, lambda d: d["graphs"]["head_5"].update(file=rel))
    refused(bundle, rel, reason, "graphs.head_5")


def test_manifest_path_symlink_to_outside(bundle, tmp_path):
    outside = tmp_path / "outside.onnx"
    shutil.copy(os.path.join(bundle, "graphs", "head_5.onnx"), outside)
    os.remove(os.path.join(bundle, "graphs", "head_5.onnx"))
    os.symlink(outside, os.path.join(bundle, "graphs", "head_5.onnx"))
    refused(bundle, "graphs/head_5.onnx", "symbolic link")


def test_manifest_path_hard_link(bundle, tmp_path):
    os.link(os.path.join(bundle, "graphs", "head_5.onnx"), tmp_path / "alias.onnx")
    refused(bundle, "graphs/head_5.onnx", "hard links")


def set_external_location(root, location):
    path = os.path.join(root, "graphs", f"{EXTERNAL}.onnx")
    model = onnx.load(path, load_external_data=False)
    changed = 0
    for tensor in model.graph.initializer:
        for kv in tensor.external_data:
            if kv.key == "location":
                kv.value = location
                changed += 1
    assert changed
    onnx.save_model(model, path)
    rehash_graph(root, EXTERNAL)


@pytest.mark.parametrize("location, reason", [("../segment_0_5.onnx.data", "'..' component"),
                                              ("/tmp/secret.data", "absolute"),
                                              ("sub/../../secret.data", "'..' component")])
def test_external_data_location_escaping(bundle, location, reason):
    set_external_location(bundle, location)
    refused(bundle, f"graphs/{EXTERNAL}.onnx", "external data location", reason)


def test_external_data_symlink(bundle, tmp_path):
    outside = tmp_path / "secret.data"
    shutil.copy(os.path.join(bundle, "graphs", f"{EXTERNAL}.onnx.data"), outside)
    os.symlink(outside, os.path.join(bundle, "graphs", "link.data"))
    set_external_location(bundle, "link.data")
    refused(bundle, f"graphs/{EXTERNAL}.onnx", "symbolic link")


def test_external_data_not_listed_in_manifest(bundle):
    shutil.copy(os.path.join(bundle, "graphs", f"{EXTERNAL}.onnx.data"), os.path.join(bundle, "graphs", "other.data"))
    set_external_location(bundle, "other.data")
    refused(bundle, f"graphs/{EXTERNAL}.onnx", "does not list")


def test_external_data_in_nested_constant(bundle):
    """An EXTERNAL tensor in a Constant attribute inside an If branch is found and refused."""
    path = os.path.join(bundle, "graphs", "head_9.onnx")
    model = onnx.load(path)
    tensor = helper.make_tensor("hidden_secret", TensorProto.FLOAT, [4], [0.0] * 4)
    tensor.ClearField("float_data")
    tensor.data_location = TensorProto.EXTERNAL
    tensor.external_data.add(key="location", value="../../../etc/passwd")
    branch = helper.make_graph([helper.make_node("Constant", [], ["c"], value=tensor)], "branch", [],
                               [helper.make_tensor_value_info("c", TensorProto.FLOAT, [4])])
    model.graph.node.append(helper.make_node("If", ["cond"], ["unused"], then_branch=branch, else_branch=branch))
    onnx.save_model(model, path)
    rehash_graph(bundle, "head_9")
    refused(bundle, "graphs/head_9.onnx", "hidden_secret", "'..' component")


def test_bad_json(bundle):
    with open(os.path.join(bundle, "manifest.json"), "a") as handle:
        handle.write("{")
    refused(bundle, "manifest.json", "not valid JSON")


def test_duplicate_key(bundle):
    with open(os.path.join(bundle, "manifest.json"), "w") as handle:
        handle.write('{"schema_version": 1, "schema_version": 2}')
    refused(bundle, "manifest.json", "duplicate key 'schema_version'")


def test_missing_key(bundle):
    edit_manifest(bundle, lambda d: d.pop("gamma"))
    refused(bundle, "manifest.json", "gamma: missing required key")


def test_wrong_type(bundle):
    edit_manifest(bundle, lambda d: d["preprocessing"]["backbone"].update(width="256"))
    refused(bundle, "manifest.json", "preprocessing.backbone.width: expected int, got str")


def test_wrong_schema_version(bundle):
    edit_manifest(bundle, lambda d: d.update(schema_version=3))
    refused(bundle, "schema_version", "unsupported version 3")


def test_exits_inconsistent_with_config(bundle):
    edit_manifest(bundle, lambda d: d.update(exits=[5, 9, 15, 18, 30]))
    refused(bundle, "exits", "differ from model.config.exits")


def test_edited_without_resigning(bundle):
    data = manifest_of(bundle)
    data["eta"]["value"] = 0.0
    with open(os.path.join(bundle, "manifest.json"), "w") as handle:
        json.dump(data, handle)
    refused(bundle, "manifest.json", "manifest_sha256", "without re-signing")


def test_io_shape_mismatch(bundle):
    edit_manifest(bundle, lambda d: d["graphs"]["segment_5_9"]["inputs"][0].update(shape=[1, 97, 128]))
    refused(bundle, "graphs/segment_5_9.onnx", "input 'hidden' shape [1, 96, 128] != manifest [1, 97, 128]")


def test_io_symbolic_dim_mismatch(bundle):
    def edit(d):
        spec = next(t for t in d["graphs"]["scorer_traj"]["inputs"] if t["name"] == "trajectories")
        spec["shape"] = ["M", 8, 3]
    edit_manifest(bundle, edit)
    refused(bundle, "graphs/scorer_traj.onnx", "'trajectories' shape ['N', 8, 3] != manifest ['M', 8, 3]")


def test_io_dtype_mismatch(bundle):
    edit_manifest(bundle, lambda d: d["graphs"]["image_encoder"]["inputs"][0].update(dtype="float16"))
    refused(bundle, "graphs/image_encoder.onnx", "'image' dtype float32 != manifest float16")


# ---------------------------------------------------------------- the text-context table

TABLE = "text/contexts.npy"


def write_table(root, array):
    """Replace the table file and re-record its hash, size and shape (re-signed), so only the check
    under test can refuse it."""
    import numpy as np

    with open(os.path.join(root, TABLE), "wb") as handle:
        np.save(handle, array, allow_pickle=True)

    def edit(d):
        d["text"]["contexts"].update(file_entry(root, TABLE))
        d["text"]["contexts"]["shape"] = list(getattr(array, "shape", ()))
    edit_manifest(root, edit)


def table_of(root):
    import numpy as np

    return np.load(os.path.join(root, TABLE), allow_pickle=False)


def test_text_table_loads_and_covers_every_caption(bundle):
    from runtime.text import all_captions

    loaded = load_bundle(bundle, allow_unsigned=True)
    assert list(loaded.text.captions) == all_captions(tiny().to_dict())
    row = loaded.text.lookup("Vehicle fast turning left at 12.3 m/s in urban environment.")
    assert row.shape == (12, 64) and not row.flags.writeable


def test_text_table_byte_changed(bundle):
    path = os.path.join(bundle, TABLE)
    raw = bytearray(open(path, "rb").read())
    raw[-5] ^= 0xFF
    open(path, "wb").write(bytes(raw))
    refused(bundle, TABLE, "sha256", "text.contexts", "file changed")


def test_text_table_non_finite_values(bundle):
    array = table_of(bundle).copy()
    array[3, 0, 0] = float("nan")
    write_table(bundle, array)
    refused(bundle, TABLE, "NaN")


def test_text_table_missing_a_caption(bundle):
    array = table_of(bundle)[1:]
    write_table(bundle, array)

    def edit(d):
        d["text"]["contexts"]["captions"] = d["text"]["contexts"]["captions"][1:]
    edit_manifest(bundle, edit)
    refused(bundle, "text.contexts.captions", "1211 captions != the 1212", "first missing ['Vehicle cruising at 3.0")


def test_text_table_captions_reordered(bundle):
    def edit(d):
        captions = d["text"]["contexts"]["captions"]
        captions[0], captions[1] = captions[1], captions[0]
    edit_manifest(bundle, edit)
    refused(bundle, "text.contexts.captions", "or another order")


def test_text_table_shape_and_dtype_disagree_with_the_manifest(bundle):
    original = table_of(bundle)
    write_table(bundle, original.astype("float64"))
    refused(bundle, TABLE, "dtype float64 != float32")
    write_table(bundle, original)
    edit_manifest(bundle, lambda d: d["text"]["contexts"].update(shape=[1212, 11, 64]))
    refused(bundle, TABLE, "shape [1212, 12, 64] != [1212, 11, 64]")


def test_text_table_with_pickled_objects(bundle):
    import numpy as np

    write_table(bundle, np.array([{"a": 1}], dtype=object))
    edit_manifest(bundle, lambda d: d["text"]["contexts"].update(shape=[1212, 12, 64]))
    refused(bundle, TABLE, "without pickles")


def test_text_table_rows_beyond_the_prologue_input(bundle):
    import numpy as np

    write_table(bundle, np.zeros((1212, 17, 64), dtype=np.float32))
    refused(bundle, "text.contexts.shape", "17 rows per caption > text.n_tokens 16")


def test_text_table_path_escapes_the_bundle(bundle):
    edit_manifest(bundle, lambda d: d["text"]["contexts"].update(file="../contexts.npy"))
    refused(bundle, "../contexts.npy", "text.contexts")


def test_text_encoder_graph_layout_of_schema_1_is_refused(bundle):
    edit_manifest(bundle, lambda d: d["text"].update(graph="text_encoder"))
    refused(bundle, "text.graph", "replaced by the text-context table")
    edit_manifest(bundle, lambda d: d.update(schema_version=1))
    refused(bundle, "schema_version", "unsupported version 1")


def test_unknown_caption_is_a_bundle_error_naming_the_table(bundle):
    from runtime.text_table import UnknownCaption

    loaded = load_bundle(bundle, allow_unsigned=True)
    with pytest.raises(BundleError) as info:
        loaded.text.lookup("Vehicle flying at 5.0 m/s in urban environment.")
    assert isinstance(info.value, UnknownCaption)
    assert "text/contexts.npy" in str(info.value) and "'Vehicle flying at 5.0" in str(info.value)


def test_io_name_not_the_contract(bundle):
    edit_manifest(bundle, lambda d: d["graphs"]["head_5"]["outputs"][0].update(name="traj"))
    refused(bundle, "graphs.head_5.outputs", "contract ['trajectory']")


def test_custom_op_domain(bundle):
    path = os.path.join(bundle, "graphs", "head_5.onnx")
    model = onnx.load(path)
    model.graph.node.append(helper.make_node("Evil", ["trajectory"], ["x"], domain="com.evil"))
    onnx.save_model(model, path)
    rehash_graph(bundle, "head_5")
    refused(bundle, "graphs/head_5.onnx", "non-standard operator domains ['com.evil']")


def test_sessions_run_the_validated_bytes_not_a_file_swapped_afterwards(bundle):
    """Time of check vs time of use: a graph replaced on disk after load_bundle is never what runs."""
    import numpy as np

    from runtime.planner import Runtime

    loaded = load_bundle(bundle, allow_unsigned=True)
    reference = Runtime(loaded).plan(np.zeros((128, 256, 3), np.uint8), np.zeros((4, 7), np.float32),
                                     np.array([0, 1, 0, 0], np.float32), seed=0, mode="trace")
    for name, spec in loaded.graphs.items():
        if not spec.external_data:
            with open(spec.file.path, "wb") as handle:
                handle.write(b"not an onnx model any more")
    again = Runtime(loaded).plan(np.zeros((128, 256, 3), np.uint8), np.zeros((4, 7), np.float32),
                                 np.array([0, 1, 0, 0], np.float32), seed=0, mode="trace")
    assert np.array_equal(again.trajectory, reference.trajectory)
    assert [a.q for a in again.attempts] == [a.q for a in reference.attempts]
