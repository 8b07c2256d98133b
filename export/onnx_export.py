"""Export one wrapper nn.Module to one checked ONNX file.

Contract of every file written here:
- opset `opset` of the standard domain only (no custom or contrib ops, no local functions);
- no float64 and no complex tensors anywhere (inputs, outputs, initializers, intermediate values,
  Constant/Cast attributes);
- passes `onnx.checker.check_model(path, full_check=True)`;
- weights inline, or, when the initializers pass `external_threshold_bytes` (or `external="always"`),
  in one ONNX external-data file `<file name>.data` beside the graph with a relative location.

The exporter is the TorchScript tracer (`torch.onnx.export(..., dynamo=False)`), the one path kept. Both
exporters give checker-clean, standard-domain opset-18 graphs of the same accuracy for every tiny graph
(max abs vs PyTorch within 2e-6 of each other), but on the 2-core development machine the dynamo path
took 867 s for the 17 tiny graphs against 107 s for the tracer (each DDIM-unrolled head: 55-150 s against
8-14 s). The tracer's two quirks are repaired here: outputs that constant folding turned into
initializers get an Identity with the contract name, and inputs the computation never reads (a head's
noise_steps when ddim_eta = 0) are put back, so every graph of a kind has the contract signature. The
tracer's tanh-GELU is rewritten into the equivalent form onnxruntime fuses (export/gelu_form.py).
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import tempfile
import os
import warnings
from pathlib import Path

import onnx

from export.gelu_form import fusable_tanh_gelu

DEFAULT_OPSET = 18
PROTOBUF_LIMIT_BYTES = 2 * 1024**3
# Leave room for the graph itself next to the weights under the 2 GiB protobuf limit.
DEFAULT_EXTERNAL_THRESHOLD_BYTES = PROTOBUF_LIMIT_BYTES - 64 * 1024**2
EXTERNAL_MODES = ("auto", "always", "never")
STANDARD_DOMAINS = ("", "ai.onnx")
_FORBIDDEN_TYPES = {
    onnx.TensorProto.DOUBLE: "float64",
    onnx.TensorProto.COMPLEX64: "complex64",
    onnx.TensorProto.COMPLEX128: "complex128",
}


class ExportCheckError(RuntimeError):
    """An exported graph breaks the bundle's graph contract (message names the file and the problem)."""


@dataclasses.dataclass(frozen=True)
class TensorSignature:
    name: str
    shape: tuple  # ints, or strings for dynamic dims
    dtype: str    # numpy name

    def to_dict(self) -> dict:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}


@dataclasses.dataclass(frozen=True)
class ExportedGraph:
    """What was written: paths are absolute; `external_data` lists the data files (possibly empty)."""

    name: str
    path: Path
    external_data: tuple[Path, ...]
    inputs: tuple[TensorSignature, ...]
    outputs: tuple[TensorSignature, ...]
    parameters: int
    opset: int
    traced_outputs: tuple | None = dataclasses.field(default=None, compare=False, repr=False)
    """The module's outputs from the tracing run (reference_outputs="trace" only)."""


def export_graph(module, example_inputs: dict, output_names: list[str], path: Path, *,
                 dynamic_dims: dict[str, dict[int, str]] | None = None, opset: int = DEFAULT_OPSET,
                 external: str = "auto",
                 external_threshold_bytes: int = DEFAULT_EXTERNAL_THRESHOLD_BYTES,
                 reference_outputs=None) -> ExportedGraph:
    """Export `module(*example_inputs.values())` to `path` and check the result.

    example_inputs: ordered {graph input name: torch.Tensor}; the module's forward takes them
    positionally in this order and returns a tensor or a tuple in `output_names` order.
    dynamic_dims: {input name: {axis: symbol}} for dims that stay symbolic (e.g. the candidate count N).
    reference_outputs: the module's outputs on these inputs when the caller has them (a tensor or a tuple;
    saves one forward of a large graph), "trace" to take them from the exporter's own tracing run (a
    forward hook; returned as `ExportedGraph.traced_outputs`), else None: one forward here first.
    """
    import torch

    if external not in EXTERNAL_MODES:
        raise ValueError(f"external must be one of {EXTERNAL_MODES}, got {external!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data_path = path.with_name(path.name + ".data")
    for stale in (path, data_path):
        if stale.exists():
            stale.unlink()
    module = module.eval()
    args = tuple(example_inputs.values())
    reference = reference_outputs
    captured = []
    hook = module.register_forward_hook(lambda _m, _a, out: captured.append(out)) if reference == "trace" else None
    if reference is None:
        with torch.no_grad():
            reference = module(*args)
    axes = {name: dict(dims) for name, dims in (dynamic_dims or {}).items()}
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=f".{path.stem}.") as scratch:
        raw_path = Path(scratch) / path.name
        with warnings.catch_warnings(), torch.no_grad(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            torch.onnx.export(module, args, str(raw_path), dynamo=False, opset_version=opset,
                              input_names=list(example_inputs), output_names=list(output_names),
                              dynamic_axes=axes or None, do_constant_folding=True)
        if hook is not None:
            hook.remove()
            if len(captured) != 1:
                raise ExportCheckError(f"{path.name}: the tracer ran the module {len(captured)} times, expected once")
            reference = captured[0]
        proto = onnx.load(str(raw_path))  # resolves external data written beside the scratch file
    reference = reference if isinstance(reference, tuple) else (reference,)
    _name_constant_outputs(proto, list(output_names))
    _restore_unused_inputs(proto, example_inputs, axes)
    fusable_tanh_gelu(proto)
    _set_output_shapes(proto, dict(zip(output_names, reference)), axes)
    weight_bytes = sum(_tensor_bytes(t) for t in proto.graph.initializer)
    use_external = external == "always" or (external == "auto" and weight_bytes > external_threshold_bytes)
    if use_external:
        onnx.save_model(proto, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                        location=data_path.name, size_threshold=1024, convert_attribute=False)
    else:
        onnx.save_model(proto, str(path))
    if use_external and not data_path.exists():
        raise ExportCheckError(f"{path.name}: external data was requested but {data_path.name} was not written")
    if not use_external and data_path.exists():
        data_path.unlink()
    parameters = sum(p.numel() for p in module.parameters())
    check_graph_file(path, opset=opset, expect_external=use_external)
    inputs, outputs = read_io_signature(path)
    if [t.name for t in inputs] != list(example_inputs) or [t.name for t in outputs] != list(output_names):
        raise ExportCheckError(f"{path.name}: graph IO names {[t.name for t in inputs]} -> "
                               f"{[t.name for t in outputs]} differ from the requested "
                               f"{list(example_inputs)} -> {list(output_names)}")
    return ExportedGraph(name=path.stem, path=path, external_data=(data_path,) if use_external else (),
                         inputs=inputs, outputs=outputs, parameters=parameters, opset=opset,
                         traced_outputs=reference if reference_outputs == "trace" else None)


def _name_constant_outputs(proto, output_names: list[str]) -> None:
    """Constant folding can replace an output that depends on no input (the prologue's e0 rows) by an
    initializer named after it; route such an output through an Identity node carrying the contract name."""
    for value, wanted in zip(proto.graph.output, output_names):
        if value.name != wanted:
            proto.graph.node.append(onnx.helper.make_node("Identity", [value.name], [wanted],
                                                          name=f"output_{wanted}"))
            value.name = wanted


def _restore_unused_inputs(proto, example_inputs: dict, dynamic_dims: dict) -> None:
    """The TorchScript exporter drops inputs the computation never reads (a head's noise_steps when
    ddim_eta = 0); put them back, in contract order, so every graph of a kind has the same signature."""
    present = {v.name: v for v in proto.graph.input}
    initializers = {t.name for t in proto.graph.initializer}
    ordered = []
    for name, tensor in example_inputs.items():
        if name in present:
            ordered.append(present[name])
            continue
        shape = list(tensor.shape)
        for axis, symbol in dynamic_dims.get(name, {}).items():
            shape[axis] = symbol
        elem = onnx.helper.np_dtype_to_tensor_dtype(tensor.detach().cpu().numpy().dtype)
        ordered.append(onnx.helper.make_tensor_value_info(name, elem, shape))
    rest = [v for v in proto.graph.input if v.name not in example_inputs and v.name in initializers]
    del proto.graph.input[:]
    proto.graph.input.extend(ordered + rest)


def _set_output_shapes(proto, reference: dict, dynamic_dims: dict) -> None:
    """Write the static output shapes PyTorch produced into the graph outputs (the tracer leaves some
    symbolic, e.g. after a Pad), keeping only the declared dynamic dims symbolic."""
    for value in proto.graph.output:
        tensor = reference[value.name]
        shape = list(tensor.shape)
        for axis, symbol in dynamic_dims.get(value.name, {}).items():
            shape[axis] = symbol
        elem = onnx.helper.np_dtype_to_tensor_dtype(tensor.detach().cpu().numpy().dtype)
        value.CopyFrom(onnx.helper.make_tensor_value_info(value.name, elem, shape))


def _tensor_bytes(tensor) -> int:
    if tensor.HasField("raw_data"):
        return len(tensor.raw_data)
    count = 1
    for d in tensor.dims:
        count *= d
    return count * onnx.helper.tensor_dtype_to_np_dtype(tensor.data_type).itemsize


def check_graph_file(path: Path, *, opset: int, expect_external: bool | None = None) -> None:
    """Raise ExportCheckError unless the file at `path` meets the module's graph contract."""
    path = Path(path)
    name = path.name
    try:
        onnx.checker.check_model(str(path), full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ExportCheckError(f"{name}: onnx.checker failed: {exc}") from exc
    model = onnx.load(str(path), load_external_data=False)
    imports = {o.domain: o.version for o in model.opset_import}
    foreign = sorted(d for d in imports if d not in STANDARD_DOMAINS)
    if foreign:
        raise ExportCheckError(f"{name}: imports non-standard opset domain(s) {foreign}")
    version = imports.get("", imports.get("ai.onnx"))
    if version != opset:
        raise ExportCheckError(f"{name}: standard-domain opset is {version}, expected {opset}")
    if len(model.functions):
        raise ExportCheckError(f"{name}: contains local functions "
                               f"{[f.domain + '::' + f.name for f in model.functions]}")
    for graph in _graphs(model.graph):
        for node in graph.node:
            if node.domain not in STANDARD_DOMAINS:
                raise ExportCheckError(f"{name}: node {node.name!r} uses op {node.domain}::{node.op_type}")
    _check_no_forbidden_types(model, name)
    external = [t.name for g in _graphs(model.graph) for t in _tensors(g)
                if t.data_location == onnx.TensorProto.EXTERNAL]
    if expect_external is False and external:
        raise ExportCheckError(f"{name}: {len(external)} tensor(s) unexpectedly stored as external data")
    if expect_external is True and not external:
        raise ExportCheckError(f"{name}: external data was requested but every tensor is inline")
    for tensor in (t for g in _graphs(model.graph) for t in _tensors(g)
                   if t.data_location == onnx.TensorProto.EXTERNAL):
        location = {e.key: e.value for e in tensor.external_data}.get("location", "")
        if location != name + ".data":
            raise ExportCheckError(f"{name}: tensor {tensor.name!r} has external location {location!r}, "
                                   f"expected {name + '.data'!r}")


def _graphs(graph):
    yield graph
    for node in graph.node:
        for attr in node.attribute:
            if attr.type == onnx.AttributeProto.GRAPH:
                yield from _graphs(attr.g)
            elif attr.type == onnx.AttributeProto.GRAPHS:
                for sub in attr.graphs:
                    yield from _graphs(sub)


def _tensors(graph):
    yield from graph.initializer
    for node in graph.node:
        for attr in node.attribute:
            if attr.type == onnx.AttributeProto.TENSOR:
                yield attr.t
            elif attr.type == onnx.AttributeProto.TENSORS:
                yield from attr.tensors


def _check_no_forbidden_types(model, name: str) -> None:
    inferred = onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=False)
    for graph in _graphs(inferred.graph):
        for value in list(graph.input) + list(graph.output) + list(graph.value_info):
            elem = value.type.tensor_type.elem_type
            if elem in _FORBIDDEN_TYPES:
                raise ExportCheckError(f"{name}: value {value.name!r} is {_FORBIDDEN_TYPES[elem]}")
        for tensor in _tensors(graph):
            if tensor.data_type in _FORBIDDEN_TYPES:
                raise ExportCheckError(f"{name}: tensor {tensor.name!r} is {_FORBIDDEN_TYPES[tensor.data_type]}")
        for node in graph.node:
            for attr in node.attribute:
                if node.op_type == "Cast" and attr.name == "to" and attr.i in _FORBIDDEN_TYPES:
                    raise ExportCheckError(f"{name}: Cast node {node.name!r} casts to {_FORBIDDEN_TYPES[attr.i]}")


def read_io_signature(path: Path) -> tuple[tuple[TensorSignature, ...], tuple[TensorSignature, ...]]:
    """Graph inputs (initializers excluded) and outputs as written in the ONNX file at `path`."""
    model = onnx.load(str(path), load_external_data=False)
    initializers = {t.name for t in model.graph.initializer}

    def signature(value) -> TensorSignature:
        tensor_type = value.type.tensor_type
        shape = tuple(d.dim_value if d.HasField("dim_value") else (d.dim_param or "?")
                      for d in tensor_type.shape.dim)
        dtype = onnx.helper.tensor_dtype_to_np_dtype(tensor_type.elem_type).name
        return TensorSignature(value.name, shape, dtype)

    inputs = tuple(signature(v) for v in model.graph.input if v.name not in initializers)
    outputs = tuple(signature(v) for v in model.graph.output)
    return inputs, outputs


def file_sha256(path: Path) -> str:
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def file_size(path: Path) -> int:
    return os.path.getsize(path)
