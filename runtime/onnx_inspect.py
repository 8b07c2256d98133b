"""Read ONNX graph metadata without executing anything: IO signature, opsets, external-data references.

The model is parsed from bytes the caller has already hashed (no second read of the file, no external
data loaded). Every TensorProto that can carry external data is visited: graph initializers, sparse
initializers, Constant and other node attributes (t, tensors, sparse tensors), subgraphs (If/Loop/Scan
bodies) at any depth, and the bodies of model-local functions.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

from runtime.onnx_proto import NUMPY_NAMES, AttributeProto, GraphProto, ModelProto, TensorProto

_EXTERNAL_KEYS = frozenset({"location", "offset", "length", "checksum", "basepath"})
_STANDARD_DOMAINS = frozenset({"", "ai.onnx"})


@dataclass(frozen=True)
class ExternalRef:
    """One tensor stored outside the .onnx file: `location` relative to the model's folder."""

    tensor: str
    location: str | None
    offset: int
    length: int | None
    problem: str | None  # set when the entry itself is malformed


def parse_model(raw: bytes) -> ModelProto:
    """ModelProto from bytes; external data stays unloaded (the bytes never name a file to open)."""
    model = ModelProto()
    model.ParseFromString(raw)
    return model


def _dtype_name(elem_type: int) -> str:
    if elem_type in NUMPY_NAMES:
        return NUMPY_NAMES[elem_type]
    # a type numpy lacks (string, bfloat16, float8...): its ONNX name
    return TensorProto.DataType.Name(elem_type).lower() if elem_type in TensorProto.DataType.values() \
        else f"onnx-type-{elem_type}"


def io_signature(model: ModelProto) -> tuple[list[dict], list[dict]]:
    """(inputs, outputs) as manifest-style dicts {name, dtype, shape}; shape dims int | str | None.

    Initializers listed as graph inputs (old IR) are not inputs. A dim with neither value nor name is None;
    a missing shape is None for the whole shape.
    """
    initializers = {t.name for t in model.graph.initializer}

    def describe(value_info) -> dict:
        ttype = value_info.type
        if not ttype.HasField("tensor_type"):
            return {"name": value_info.name, "dtype": f"non-tensor:{ttype.WhichOneof('value')}", "shape": None}
        tensor = ttype.tensor_type
        shape = None
        if tensor.HasField("shape"):
            shape = []
            for dim in tensor.shape.dim:
                if dim.HasField("dim_value"):
                    shape.append(int(dim.dim_value))
                elif dim.HasField("dim_param"):
                    shape.append(dim.dim_param)
                else:
                    shape.append(None)
        return {"name": value_info.name, "dtype": _dtype_name(tensor.elem_type), "shape": shape}

    inputs = [describe(v) for v in model.graph.input if v.name not in initializers]
    outputs = [describe(v) for v in model.graph.output]
    return inputs, outputs


def _tensors_in_graph(graph: GraphProto) -> Iterator[TensorProto]:
    yield from graph.initializer
    for sparse in graph.sparse_initializer:
        yield sparse.values
        yield sparse.indices
    for node in graph.node:
        yield from _tensors_in_nodes([node])


def _tensors_in_nodes(nodes) -> Iterator[TensorProto]:
    for node in nodes:
        for attr in node.attribute:
            if attr.type == AttributeProto.TENSOR or attr.HasField("t"):
                yield attr.t
            yield from attr.tensors
            if attr.HasField("sparse_tensor"):
                yield attr.sparse_tensor.values
                yield attr.sparse_tensor.indices
            for sparse in attr.sparse_tensors:
                yield sparse.values
                yield sparse.indices
            if attr.HasField("g"):
                yield from _tensors_in_graph(attr.g)
            for sub in attr.graphs:
                yield from _tensors_in_graph(sub)


def all_tensors(model: ModelProto) -> Iterator[TensorProto]:
    yield from _tensors_in_graph(model.graph)
    for function in model.functions:
        yield from _tensors_in_nodes(function.node)


def external_refs(model: ModelProto) -> list[ExternalRef]:
    """Every tensor whose data_location is EXTERNAL, with its parsed (not yet path-checked) location."""
    refs = []
    for tensor in all_tensors(model):
        if tensor.data_location != TensorProto.EXTERNAL:
            continue
        entries: dict[str, str] = {}
        problem = None
        for kv in tensor.external_data:
            if kv.key not in _EXTERNAL_KEYS:
                problem = f"unknown external_data key {kv.key!r}"
            elif kv.key in entries:
                problem = f"duplicate external_data key {kv.key!r}"
            entries[kv.key] = kv.value
        if "basepath" in entries:
            problem = "external_data sets 'basepath'"
        offset, length = 0, None
        try:
            offset = int(entries.get("offset", "0"))
            length = int(entries["length"]) if "length" in entries else None
            if offset < 0 or (length is not None and length < 0):
                problem = problem or "negative offset or length"
        except ValueError:
            problem = problem or "offset/length are not integers"
        if "location" not in entries:
            problem = problem or "external tensor without a location"
        refs.append(ExternalRef(tensor.name, entries.get("location"), offset, length, problem))
    return refs


def non_standard_domains(model: ModelProto) -> list[str]:
    """Operator domains used by nodes that are neither standard ONNX nor a function defined in the model."""
    local = {f.domain for f in model.functions}
    used = set()

    def visit(nodes) -> None:
        for node in nodes:
            used.add(node.domain)
            for attr in node.attribute:
                if attr.HasField("g"):
                    visit(attr.g.node)
                for sub in attr.graphs:
                    visit(sub.node)

    visit(model.graph.node)
    for function in model.functions:
        visit(function.node)
    return sorted(d for d in used if d not in _STANDARD_DOMAINS and d not in local)


def default_opset(model: ModelProto) -> int | None:
    for entry in model.opset_import:
        if entry.domain in _STANDARD_DOMAINS:
            return int(entry.version)
    return None
