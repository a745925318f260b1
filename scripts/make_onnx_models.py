#!/usr/bin/env python3
"""Builds the small ONNX models the tests run, with the `onnx` package (no trained weights, no
downloads). Usage: make_onnx_models.py OUT_DIR

dense_relu.onnx:  Y = Relu(X @ W + B), X: [batch, 4] float32, W: 4x3, B: 3 (dynamic batch).
W[i, j] = (i + 1) * (j - 1) + 0.5 * j,  B[j] = 0.25 * j - 0.5  (the Rust test recomputes these).

bright_v8.onnx, bright_v5.onnx:  constructed "detectors" of bright regions, in the two YOLO output
layouts (vision/src/yolo.rs). Input `images`: [1, 3, 384, 640] float32 (NCHW, H=384, W=640, RGB in
[0, 1]). C = 2 classes ("plate", "other"), A = 8 anchors; boxes are (cx, cy, w, h) in input pixels.
  mask = mean over channels > 0.5; the box of the mask is [x_min, y_min, x_max + 1, y_max + 1]
  (pixel edges; x/y min/max via Where on coordinate grids + ReduceMin/ReduceMax).
  anchor 0: the box, class-0 score 0.9
  anchor 1: the box shifted by (+2, +2) px, class-0 score 0.8   (NMS removes it)
  anchor 2: the box shifted by (-3, -3) px, class-0 score 0.7   (NMS removes it)
  anchor 3: the box, class-1 score 0.6, class-0 score 0.05      (class-aware NMS keeps it, class 1)
  anchors 4..7: 8x8 px boxes near the corners, class-0 score 0.01 (below any sane threshold)
  With no bright pixel, boxes and scores are all 0 (everything is multiplied by ReduceMax(mask)).
bright_v8.onnx: output `output0` [1, 4 + C, A] = [1, 6, 8], columns (cx, cy, w, h, class scores).
bright_v5.onnx: output `output0` [1, A, 5 + C] = [1, 8, 7], rows (cx, cy, w, h, objectness, class
  scores); objectness 0.95 for anchors 0..3 with the class scores above, so objectness x class =
  0.855, 0.76, 0.665, 0.57 (class 1); anchors 4..7: objectness 0.1, class-0 score 0.1 (0.01).

corner_heatmaps.onnx:  a constructed corner-keypoint network (vision/src/keypoints.rs, `heatmaps`
output). Input `image`: [1, 1, 256, 256] float32 (grey in [0, 1]). Output `heatmaps`:
[1, 4, 64, 64] float32, one channel per corner type of a bright quadrilateral on a dark background,
in the order top-left, top-right, bottom-right, bottom-left (the bright region lies below-right,
below-left, above-left, above-right of the corner).
  Pad 4 px (edge mode, so the frame border is no edge), then one Conv (8 output channels, 9x9,
  weights on the offsets dx, dy in -4..4, 0 on the centre row and column):
    channels 0..3 "quadrant": +1 in the quadrant the bright region occupies for that corner type,
      -1/3 in the other three (sums to 0: no response on flat regions);
    channels 4..7 "saddle": +1 in that quadrant and the diagonally opposite one, -1 in the other
      two (no response on flat regions nor along straight edges, but the same response to the
      opposite corner type).
  AveragePool 4x4, stride 4 (heatmap pixel i covers input pixels [4i, 4i + 4), centre
  4i + 1.5 = (i + 0.5) * 4 - 0.5), then per corner type Min(quadrant, saddle) and Relu: the
  quadrant kernel alone also answers along the two edges at 2/3 of its corner peak, which skews
  the peak into the quadrilateral by about 1.5 input px; the saddle has no edge response, the
  quadrant kernel tells the corner types apart. Finally divided by the largest pooled response of
  an ideal contrast-1 axis-aligned corner (corner_peak(): 12.25, over the 16 placements of the
  corner in a pooling cell; the kernels' positive mass is 16), so a clean corner of contrast c
  peaks near c (the tests' 25 -> 230 corners: 0.5 to 0.8).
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


YOLO_H, YOLO_W = 384, 640
YOLO_CLASSES = 2
# (cx, cy, w, h) of anchors 4..7, in input pixels.
YOLO_SMALL_BOXES = [
    [20.0, 20.0, 8.0, 8.0],
    [620.0, 20.0, 8.0, 8.0],
    [20.0, 364.0, 8.0, 8.0],
    [620.0, 364.0, 8.0, 8.0],
]


def bright_detector(layout):
    """The bright-region "detector" of the module docstring; layout "v8" or "v5"."""
    c = YOLO_CLASSES
    ys, xs = np.meshgrid(
        np.arange(YOLO_H, dtype=np.float32), np.arange(YOLO_W, dtype=np.float32), indexing="ij"
    )  # [H, W] pixel coordinates
    shifts = np.array([[0, 0, 0, 0], [2, 2, 0, 0], [-3, -3, 0, 0], [0, 0, 0, 0]], dtype=np.float32)
    # Per anchor: v8 (class 0, class 1) scores; v5 (objectness, class 0, class 1).
    big = [[0.9, 0.0], [0.8, 0.0], [0.7, 0.0], [0.05, 0.6]]
    if layout == "v5":
        scores = np.array([[0.95] + s for s in big] + [[0.1, 0.1, 0.0]] * 4, dtype=np.float32)
    else:
        scores = np.array(big + [[0.01, 0.0]] * 4, dtype=np.float32)
    consts = {
        "half": np.array(0.5, dtype=np.float32),
        "one": np.array(1.0, dtype=np.float32),
        "two": np.array(2.0, dtype=np.float32),
        "big": np.array(1e6, dtype=np.float32),
        "neg_big": np.array(-1e6, dtype=np.float32),
        "xs": xs[None],
        "ys": ys[None],
        "shifts": shifts,
        "small_boxes": np.array(YOLO_SMALL_BOXES, dtype=np.float32),
        "scores": scores,
    }
    n = helper.make_node
    nodes = [
        n("ReduceMean", ["images"], ["mean"], axes=[1], keepdims=0),  # [1, H, W]
        n("Greater", ["mean", "half"], ["mask"]),
        n("Cast", ["mask"], ["mask_f"], to=TensorProto.FLOAT),
        n("ReduceMax", ["mask_f"], ["any"], keepdims=0),  # scalar: 1 if any bright pixel, else 0
    ]
    for axis, grid in (("x", "xs"), ("y", "ys")):
        nodes += [
            n("Where", ["mask", grid, "big"], [f"{axis}_in_lo"]),
            n("Where", ["mask", grid, "neg_big"], [f"{axis}_in_hi"]),
            n("ReduceMin", [f"{axis}_in_lo"], [f"{axis}0"], axes=[0, 1, 2], keepdims=0),  # scalar
            n("ReduceMax", [f"{axis}_in_hi"], [f"{axis}_last"], axes=[0, 1, 2], keepdims=0),
            n("Add", [f"{axis}_last", "one"], [f"{axis}1"]),  # pixel edge after the last bright pixel
            n("Add", [f"{axis}0", f"{axis}1"], [f"{axis}_sum"]),
            n("Div", [f"{axis}_sum", "two"], [f"c{axis}"]),
            n("Sub", [f"{axis}1", f"{axis}0"], [f"{axis}_size"]),
        ]
    nodes += [
        n("Unsqueeze", ["cx", "ax0"], ["cx1"]),
        n("Unsqueeze", ["cy", "ax0"], ["cy1"]),
        n("Unsqueeze", ["x_size", "ax0"], ["w1"]),
        n("Unsqueeze", ["y_size", "ax0"], ["h1"]),
        n("Concat", ["cx1", "cy1", "w1", "h1"], ["box"], axis=0),  # [4]
        n("Add", ["box", "shifts"], ["big_boxes"]),  # [4, 4]: anchors 0..3
        n("Concat", ["big_boxes", "small_boxes"], ["boxes"], axis=0),  # [A, 4]
        n("Mul", ["boxes", "any"], ["boxes_g"]),
        n("Mul", ["scores", "any"], ["scores_g"]),
        n("Concat", ["boxes_g", "scores_g"], ["rows"], axis=1),  # [A, 4 + C] or [A, 5 + C]
    ]
    if layout == "v8":
        nodes += [
            n("Transpose", ["rows"], ["cols"], perm=[1, 0]),  # [4 + C, A]
            n("Unsqueeze", ["cols", "ax0"], ["output0"]),
        ]
        out_shape = [1, 4 + c, 8]
    else:
        nodes += [n("Unsqueeze", ["rows", "ax0"], ["output0"])]
        out_shape = [1, 8, 5 + c]
    init = [numpy_helper.from_array(v, k) for k, v in consts.items()]
    init.append(numpy_helper.from_array(np.array([0], dtype=np.int64), "ax0"))
    graph = helper.make_graph(
        nodes,
        f"bright_{layout}",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, YOLO_H, YOLO_W])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, out_shape)],
        initializer=init,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="kgrl")
    model.ir_version = 8
    onnx.checker.check_model(model, full_check=True)
    return model


CORNER_SIZE = 256
CORNER_HEATMAP = 64
CORNER_RADIUS = 4
CORNER_POOL = CORNER_SIZE // CORNER_HEATMAP
# Sign of (dx, dy) of the bright quadrant for the corner types top-left, top-right, bottom-right,
# bottom-left.
CORNER_QUADRANTS = [(1, 1), (-1, 1), (-1, -1), (1, -1)]


def corner_kernels():
    """The 8 Conv kernels of corner_heatmaps.onnx: [8, 1, 9, 9], quadrant then saddle kernels."""
    r = CORNER_RADIUS
    d = np.arange(-r, r + 1)
    dy, dx = np.meshgrid(d, d, indexing="ij")
    sx, sy = np.sign(dx), np.sign(dy)
    quadrant = np.zeros((4, 1, 2 * r + 1, 2 * r + 1), dtype=np.float32)
    saddle = np.zeros_like(quadrant)
    for c, (bx, by) in enumerate(CORNER_QUADRANTS):
        bright = (sx == bx) & (sy == by)
        quadrant[c, 0][bright] = 1.0
        quadrant[c, 0][(sx != 0) & (sy != 0) & ~bright] = -1.0 / 3.0
        saddle[c, 0] = sx * sy * bx * by
    return np.concatenate([quadrant, saddle])


def corner_response(image, kernels):
    """Numpy reference of the model before the normalisation: [4, H / 4, W / 4]."""
    r = CORNER_RADIUS
    padded = np.pad(image, r, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, (2 * r + 1, 2 * r + 1))
    conv = np.einsum("yxij,kij->kyx", windows, kernels[:, 0])
    h, w = image.shape
    p = CORNER_POOL
    pooled = conv.reshape(8, h // p, p, w // p, p).mean(axis=(2, 4))
    return np.maximum(np.minimum(pooled[:4], pooled[4:]), 0.0)


def corner_peak(kernels):
    """The largest pooled top-left response to an ideal contrast-1 corner, over its 16 placements
    in a pooling cell (the normalisation of corner_heatmaps.onnx)."""
    n = 8 * CORNER_POOL
    best = 0.0
    for oy in range(CORNER_POOL):
        for ox in range(CORNER_POOL):
            image = np.zeros((n, n))
            image[n // 2 + oy :, n // 2 + ox :] = 1.0
            best = max(best, float(corner_response(image, kernels)[0].max()))
    return best


def corner_heatmaps():
    """The corner keypoint network of the module docstring."""
    r = CORNER_RADIUS
    kernels = corner_kernels()
    peak = corner_peak(kernels)
    n = helper.make_node
    init = [
        numpy_helper.from_array(kernels, "W"),
        numpy_helper.from_array(np.array([0, 0, r, r, 0, 0, r, r], dtype=np.int64), "pads"),
        numpy_helper.from_array(np.array([4, 4], dtype=np.int64), "split"),
        numpy_helper.from_array(np.array(peak, dtype=np.float32), "peak"),
    ]
    nodes = [
        n("Pad", ["image", "pads"], ["padded"], mode="edge"),
        n("Conv", ["padded", "W"], ["response"], kernel_shape=[2 * r + 1, 2 * r + 1]),  # [1, 8, 256, 256]
        n(
            "AveragePool",
            ["response"],
            ["pooled"],
            kernel_shape=[CORNER_POOL, CORNER_POOL],
            strides=[CORNER_POOL, CORNER_POOL],
        ),  # [1, 8, 64, 64]
        n("Split", ["pooled", "split"], ["quadrant", "saddle"], axis=1),
        n("Min", ["quadrant", "saddle"], ["both"]),
        n("Relu", ["both"], ["positive"]),
        n("Div", ["positive", "peak"], ["heatmaps"]),
    ]
    graph = helper.make_graph(
        nodes,
        "corner_heatmaps",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 1, CORNER_SIZE, CORNER_SIZE])],
        [helper.make_tensor_value_info("heatmaps", TensorProto.FLOAT, [1, 4, CORNER_HEATMAP, CORNER_HEATMAP])],
        initializer=init,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="kgrl")
    model.ir_version = 8
    onnx.checker.check_model(model, full_check=True)
    return model


def main():
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    models = {
        "dense_relu.onnx": dense_relu(),
        "bright_v8.onnx": bright_detector("v8"),
        "bright_v5.onnx": bright_detector("v5"),
        "corner_heatmaps.onnx": corner_heatmaps(),
    }
    for name, model in models.items():
        onnx.save(model, out / name)
        print(f"wrote {out / name}")


if __name__ == "__main__":
    main()
