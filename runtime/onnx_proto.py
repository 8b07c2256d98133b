"""The ONNX protobuf classes (ModelProto, TensorProto, AttributeProto) without importing the onnx package.

The runtime only parses graphs, which needs the generated protobuf module `onnx/onnx_ml_pb2.py` and
google.protobuf; `import onnx` also imports its helpers, checker, reference evaluator and ml_dtypes, which
took 1.2-2.3 s of a 3.5 s cold start on the 2-core machine (measured with `python -X importtime`). So this
module loads that one generated file under its own name, `onnx.onnx_ml_pb2`; a later `import onnx` finds
it in sys.modules and shares the same classes and descriptor pool. When onnx is already imported, its
module is used as is.
"""
from __future__ import annotations

import importlib.util
import os
import sys

_NAME = "onnx.onnx_ml_pb2"


def _load():
    if _NAME in sys.modules:
        return sys.modules[_NAME]
    if "onnx" in sys.modules:
        return importlib.import_module(_NAME)
    package = importlib.util.find_spec("onnx")  # locates the package without executing its __init__
    if package is None or not package.submodule_search_locations:
        raise ImportError("the onnx package is not installed (runtime/ reads graphs with its protobuf module)")
    path = os.path.join(list(package.submodule_search_locations)[0], "onnx_ml_pb2.py")
    spec = importlib.util.spec_from_file_location(_NAME, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[_NAME] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[_NAME]
        raise
    return module


pb2 = _load()
ModelProto = pb2.ModelProto
GraphProto = pb2.GraphProto
TensorProto = pb2.TensorProto
AttributeProto = pb2.AttributeProto

# TensorProto.DataType -> numpy dtype name, for the types numpy has (onnx.helper.tensor_dtype_to_np_dtype).
NUMPY_NAMES = {
    TensorProto.FLOAT: "float32", TensorProto.UINT8: "uint8", TensorProto.INT8: "int8",
    TensorProto.UINT16: "uint16", TensorProto.INT16: "int16", TensorProto.INT32: "int32",
    TensorProto.INT64: "int64", TensorProto.BOOL: "bool", TensorProto.FLOAT16: "float16",
    TensorProto.DOUBLE: "float64", TensorProto.UINT32: "uint32", TensorProto.UINT64: "uint64",
    TensorProto.COMPLEX64: "complex64", TensorProto.COMPLEX128: "complex128",
}
