"""Which ops does onnxruntime's CPU provider run in float16: natively, or through its InsertCastTransformer
(an fp32 kernel between inserted Cast nodes)? One single-node graph per op at ORT_ENABLE_BASIC; the saved
optimized model tells which. Also one real-width DiT projection ([2640, 3072] x [3072, 3072]) timed in
fp16 and fp32 on one thread.

    python -m bench.ort_fp16_ops      (results for onnxruntime 1.32.0 CPU are in the issue-11 note)
"""
from __future__ import annotations

import os
import tempfile
import time

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

F16 = TensorProto.FLOAT16


def _model(nodes, inputs, outputs, initializers=()):
    model = helper.make_model(helper.make_graph(nodes, "g", inputs, outputs, initializer=list(initializers)),
                              opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    return model


def fp16_support(op: str, shapes: list[list[int]], attrs=None, initializers=()) -> str:
    """'native fp16', 'via N inserted Cast (fp32 kernel)' or 'refused (...)' for one op on the CPU provider."""
    names = [f"x{i}" for i in range(len(shapes))]
    model = _model([helper.make_node(op, names + [t.name for t in initializers], ["y"], **(attrs or {}))],
                   [helper.make_tensor_value_info(n, F16, s) for n, s in zip(names, shapes)],
                   [helper.make_tensor_value_info("y", F16, None)], initializers)
    with tempfile.TemporaryDirectory() as scratch:
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
        options.optimized_model_filepath = os.path.join(scratch, "optimized.onnx")
        try:
            session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
            session.run(None, {n: np.random.rand(*s).astype(np.float16) for n, s in zip(names, shapes)})
        except Exception as exc:  # noqa: BLE001 - the refusal is the answer
            return f"refused ({str(exc).splitlines()[0][:80]})"
        casts = sum(node.op_type == "Cast" for node in onnx.load(options.optimized_model_filepath).graph.node)
    return "native fp16" if casts == 0 else f"via {casts} inserted Cast (fp32 kernel)"


def matmul_ms(dtype) -> float:
    weight = numpy_helper.from_array((np.random.rand(3072, 3072) * 0.01).astype(dtype), "w")
    elem = helper.np_dtype_to_tensor_dtype(np.dtype(dtype))
    model = _model([helper.make_node("MatMul", ["x", "w"], ["y"])],
                   [helper.make_tensor_value_info("x", elem, [2640, 3072])],
                   [helper.make_tensor_value_info("y", elem, None)], [weight])
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    x = np.random.rand(2640, 3072).astype(dtype)
    session.run(None, {"x": x})
    start = time.perf_counter()
    session.run(None, {"x": x})
    return (time.perf_counter() - start) * 1e3


def main() -> None:
    x, w, b = [2, 8, 16], [16, 16], [16]
    reshape = numpy_helper.from_array(np.array([16, 16], np.int64), "shape")
    power = numpy_helper.from_array(np.array(2, np.float16), "p")
    cases = {
        "MatMul": ("MatMul", [x, w]), "Gemm": ("Gemm", [[8, 16], w]), "Add": ("Add", [x, b]),
        "Mul": ("Mul", [x, b]), "Sub": ("Sub", [x, b]), "Div": ("Div", [x, b]),
        "Softmax": ("Softmax", [x], {"axis": -1}), "LayerNormalization": ("LayerNormalization", [x, b], {"axis": -1}),
        "Sigmoid": ("Sigmoid", [x]), "Tanh": ("Tanh", [x]), "Erf": ("Erf", [x]), "Sqrt": ("Sqrt", [x]),
        "Reciprocal": ("Reciprocal", [x]), "Pow": ("Pow", [x], None, [power]), "ReduceMean": ("ReduceMean", [x]),
        "Transpose": ("Transpose", [x]), "Concat": ("Concat", [x, x], {"axis": 1}),
        "Conv": ("Conv", [[1, 4, 8, 8], [4, 4, 3, 3]]), "Reshape": ("Reshape", [x], None, [reshape]),
        "Sin": ("Sin", [x]), "Cos": ("Cos", [x]), "Neg": ("Neg", [x]), "Exp": ("Exp", [x]),
    }
    print(f"onnxruntime {ort.__version__}, CPUExecutionProvider, float16 inputs:")
    for name, (op, shapes, *rest) in cases.items():
        attrs = rest[0] if rest else None
        inits = rest[1] if len(rest) > 1 else ()
        print(f"  {name:<20} {fp16_support(op, shapes, attrs, inits)}")
    for dtype in (np.float16, np.float32):
        ms = matmul_ms(dtype)
        print(f"MatMul [2640, 3072] x [3072, 3072] {np.dtype(dtype).name}: {ms:.0f} ms "
              f"({2 * 2640 * 3072 * 3072 / ms / 1e6:.0f} GFLOP/s, one thread)")


if __name__ == "__main__":
    main()
