#!/usr/bin/env python3
"""Builds the small ONNX models the tests run, with the `onnx` package (no trained weights, no
downloads). Usage: make_onnx_models.py OUT_DIR

dense_relu.onnx:  Y = Relu(X @ W + B), X: [batch, 4] float32, W: 4x3, B: 3 (dynamic batch).
W[i, j] = (i + 1) * (j - 1) + 0.5 * j,  B[j] = 0.25 * j - 0.5  (the Rust test recomputes these).
"""
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def dense_relu():
    w = np.array([[(i + 1) * (j - 1) + 0.5 * j for j in range(3)] for i in range(4)], dtype=np.float32)
    b = np.array([0.25 * j - 0.5 for j in range(3)], dtype=np.float32)
    graph = helper.make_graph(
        [
            helper.make_node("MatMul", ["X", "W"], ["XW"]),
            helper.make_node("Add", ["XW", "B"], ["Z"]),
            helper.make_node("Relu", ["Z"], ["Y"]),
        ],
        "dense_relu",
        [helper.make_tensor_value_info("X", TensorProto.FLOAT, ["batch", 4])],
        [helper.make_tensor_value_info("Y", TensorProto.FLOAT, ["batch", 3])],
        initializer=[numpy_helper.from_array(w, "W"), numpy_helper.from_array(b, "B")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="kgrl")
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def main():
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    onnx.save(dense_relu(), out / "dense_relu.onnx")
    print(f"wrote {out / 'dense_relu.onnx'}")


if __name__ == "__main__":
    main()
