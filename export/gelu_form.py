"""Rewrite the tracer's tanh-GELU into the form onnxruntime fuses into one FastGelu node (issue 12).

The TorchScript tracer writes `nn.GELU(approximate="tanh")` (the backbone FFN and text MLP) as nine
standard ops on x:

    u = 1 + tanh(0.7978845 * (x + 0.044715 * (x * (x * x))));  y = 0.5 * (x * u)

onnxruntime's FastGeluFusion (onnxruntime/core/optimizer/fast_gelu_fusion.cc, "second formula") matches
the same function written with Pow(x, 3) and with the 0.5 applied to x first: y = (x * 0.5) * u. The
rewrite changes only those two places, in standard ops, so the file stays opset 18 of the standard domain
and any runtime computes the same GELU; onnxruntime then runs one FastGelu kernel instead of nine
elementwise passes over [L, ffn_dim]. Multiplying by 0.5 is exact, so the reordering changes no bit; the
fused kernel rounds differently from the decomposed ops at the 1e-7 relative level (the parity
tolerances of the graphs are 1e-4 and above).
"""
from __future__ import annotations

import numpy as np
import onnx
from onnx import numpy_helper

_KAPPA = 0.044715
_BETA = 0.7978845834732056  # float32(sqrt(2 / pi)), as both the tracer and onnxruntime write it
_THREE, _HALF = "gelu_tanh_three", "gelu_tanh_half"


def _scalar(name: str, constants: dict) -> float | None:
    value = constants.get(name)
    if value is None or value.size != 1:
        return None
    return float(value.reshape(()))


def fusable_tanh_gelu(proto: onnx.ModelProto) -> int:
    """Rewrite every tracer tanh-GELU of the main graph in place; returns how many were rewritten.

    A match needs the exact nine-node chain with the constants above and no other reader of its
    intermediate values; anything else is left as it is."""
    graph = proto.graph
    producer = {out: node for node in graph.node for out in node.output}
    readers: dict[str, list] = {}
    for node in graph.node:
        for name in node.input:
            readers.setdefault(name, []).append(node)
    constants = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    constants.update({node.output[0]: numpy_helper.to_array(node.attribute[0].t) for node in graph.node
                      if node.op_type == "Constant" and node.attribute and node.attribute[0].name == "value"})

    def only_reader(name: str, op_type: str):
        found = readers.get(name, [])
        return found[0] if len(found) == 1 and found[0].op_type == op_type else None

    def split(node, op_type: str, value: float | None = None):
        """(constant side, other side) of a binary node of op_type; constant side None without a value."""
        if node is None or node.op_type != op_type or len(node.input) != 2:
            return None
        a, b = node.input
        if value is None:
            return None, (a, b)
        for const, other in ((a, b), (b, a)):
            got = _scalar(const, constants)
            if got is not None and np.isclose(got, value, rtol=1e-6, atol=0.0):
                return const, other
        return None

    removed, count, halves, detached = [], 0, {}, set()
    for tanh in [n for n in graph.node if n.op_type == "Tanh"]:
        scaled = split(producer.get(tanh.input[0]), "Mul", _BETA)
        inner = scaled and split(producer.get(scaled[1]), "Add")
        if not inner:
            continue
        for x, term in (inner[1], inner[1][::-1]):
            kappa = split(producer.get(term), "Mul", _KAPPA)
            cube = kappa and producer.get(kappa[1])
            if cube is None or cube.op_type != "Mul" or x not in cube.input:
                continue
            others = [i for i in cube.input if i != x]
            square = producer.get(others[0]) if len(others) == 1 else None
            if square is None or square.op_type != "Mul" or list(square.input) != [x, x]:
                continue
            one_plus = only_reader(tanh.output[0], "Add")
            one = split(one_plus, "Add", 1.0)
            times_x = one and only_reader(one_plus.output[0], "Mul")
            half = times_x and only_reader(times_x.output[0], "Mul")
            half_split = split(half, "Mul", 0.5)
            if not (times_x and x in times_x.input and half_split):
                continue
            if len(readers.get(square.output[0], [])) != 1 or len(readers.get(cube.output[0], [])) != 1:
                continue
            cube.op_type = "Pow"
            del cube.input[:]
            cube.input.extend([x, _THREE])
            removed.append(square)
            half_dtype = constants[half_split[0]].dtype  # the tracer's 0.5, in x's dtype
            half_name = f"{_HALF}_{half_dtype.name}"
            halves.setdefault(half_name, half_dtype)
            detached.add(half_split[0])
            del times_x.input[:]
            times_x.input.extend([x, half_name])  # x * 0.5 first (exact), then * (1 + tanh)
            del half.input[:]
            half.input.extend([times_x.output[0], one_plus.output[0]])
            count += 1
            break
    still_read = {name for node in graph.node if node not in removed for name in node.input}
    removed += [n for n in graph.node if n.op_type == "Constant" and n.output[0] in detached
                and n.output[0] not in still_read]
    for node in removed:
        graph.node.remove(node)
    if count:
        graph.initializer.append(numpy_helper.from_array(np.array(3.0, np.float32), _THREE))
        graph.initializer.extend(numpy_helper.from_array(np.array(0.5, dtype), name) for name, dtype in halves.items())
    return count
