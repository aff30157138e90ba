"""Builds small ONNX models that follow the model contracts of docs/models.md, for tests.

They are not trained networks: each computes a known function of its inputs, so a test can
check that evsbox feeds the contract's tensors correctly and uses the outputs as specified.

- tracker: for each target, the event-weighted centroid (cx, cy) of `search_events` and a box
  of half the event spread (w = sqrt(12 var_x) / 2, h likewise), normalized to the search crop;
  score = total / (total + 1). The template and RGB inputs are part of the contract and ignored.
- depth: depth = 1 + (number of calls since the last state reset) everywhere, carried in the
  state (state_out = state + 1), so a test sees whether the state is kept and reset.

Usage: contract_models.py tracker OUT.onnx [SEARCH] [TEMPLATE]
       contract_models.py depth OUT.onnx [WIDTH HEIGHT]
"""
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def tracker(out, search=64, template=32):
    f = TensorProto.FLOAT
    inputs = [
        helper.make_tensor_value_info("template_rgb", f, ["N", 3, template, template]),
        helper.make_tensor_value_info("template_events", f, ["N", 1, template, template]),
        helper.make_tensor_value_info("search_rgb", f, ["N", 3, search, search]),
        helper.make_tensor_value_info("search_events", f, ["N", 1, search, search]),
    ]
    outputs = [
        helper.make_tensor_value_info("boxes", f, ["N", 4]),
        helper.make_tensor_value_info("scores", f, ["N"]),
    ]
    # Pixel-centre coordinates normalized to [0, 1].
    coords = (np.arange(search, dtype=np.float32) + 0.5) / search
    init = [
        numpy_helper.from_array(coords.reshape(1, 1, 1, search), "xs"),
        numpy_helper.from_array(coords.reshape(1, 1, search, 1), "ys"),
        numpy_helper.from_array(np.array([2, 3], dtype=np.int64), "hw_axes"),
        numpy_helper.from_array(np.array([1, 2, 3], dtype=np.int64), "chw_axes"),
        numpy_helper.from_array(np.array(1e-6, dtype=np.float32), "eps"),
        numpy_helper.from_array(np.array(1.0, dtype=np.float32), "one"),
        numpy_helper.from_array(np.array(np.sqrt(12.0) / 2.0, dtype=np.float32), "half_width"),
        numpy_helper.from_array(np.array([-1, 1], dtype=np.int64), "column"),
    ]
    n = helper.make_node
    nodes = [
        n("ReduceSum", ["search_events", "chw_axes"], ["total_k"], keepdims=1),  # [N,1,1,1]
        n("Add", ["total_k", "eps"], ["total_safe"]),
        n("Mul", ["search_events", "xs"], ["ex"]),
        n("Mul", ["search_events", "ys"], ["ey"]),
        n("ReduceSum", ["ex", "chw_axes"], ["sum_x"], keepdims=1),
        n("ReduceSum", ["ey", "chw_axes"], ["sum_y"], keepdims=1),
        n("Div", ["sum_x", "total_safe"], ["cx"]),
        n("Div", ["sum_y", "total_safe"], ["cy"]),
        n("Sub", ["xs", "cx"], ["dx"]),
        n("Sub", ["ys", "cy"], ["dy"]),
        n("Mul", ["dx", "dx"], ["dx2"]),
        n("Mul", ["dy", "dy"], ["dy2"]),
        n("Mul", ["search_events", "dx2"], ["edx2"]),
        n("Mul", ["search_events", "dy2"], ["edy2"]),
        n("ReduceSum", ["edx2", "chw_axes"], ["sum_dx2"], keepdims=1),
        n("ReduceSum", ["edy2", "chw_axes"], ["sum_dy2"], keepdims=1),
        n("Div", ["sum_dx2", "total_safe"], ["var_x"]),
        n("Div", ["sum_dy2", "total_safe"], ["var_y"]),
        n("Sqrt", ["var_x"], ["sd_x"]),
        n("Sqrt", ["var_y"], ["sd_y"]),
        n("Mul", ["sd_x", "half_width"], ["w"]),
        n("Mul", ["sd_y", "half_width"], ["h"]),
        n("Concat", ["cx", "cy", "w", "h"], ["boxes_k"], axis=1),  # [N,4,1,1]
        n("Reshape", ["boxes_k", "column"], ["boxes_flat"]),
        n("Shape", ["search_events"], ["shape"]),
        n("Gather", ["shape", "zero_index"], ["batch"], axis=0),
        n("Concat", ["batch", "four"], ["box_shape"], axis=0),
        n("Reshape", ["boxes_k", "box_shape"], ["boxes"]),
        n("Add", ["total_k", "one"], ["total_plus"]),
        n("Div", ["total_k", "total_plus"], ["score_k"]),
        n("Reshape", ["score_k", "batch"], ["scores"]),
    ]
    init += [
        numpy_helper.from_array(np.array([0], dtype=np.int64), "zero_index"),
        numpy_helper.from_array(np.array([4], dtype=np.int64), "four"),
    ]
    # "boxes_flat" is not needed; drop that node to keep the graph minimal.
    nodes = [x for x in nodes if x.output[0] != "boxes_flat"]
    graph = helper.make_graph(nodes, "evsbox-tracker-contract-test", inputs, outputs, init)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, out)


def depth(out, width=64, height=48):
    f = TensorProto.FLOAT
    state_shape = [1, 2, height // 8, width // 8]
    inputs = [
        helper.make_tensor_value_info("events", f, [1, 1, height, width]),
        helper.make_tensor_value_info("rgb", f, [1, 3, height, width]),
        helper.make_tensor_value_info("state", f, state_shape),
    ]
    outputs = [
        helper.make_tensor_value_info("depth", f, [1, 1, height, width]),
        helper.make_tensor_value_info("state_out", f, state_shape),
    ]
    init = [
        numpy_helper.from_array(np.array(1.0, dtype=np.float32), "one"),
        numpy_helper.from_array(np.array([1, 2, 3], dtype=np.int64), "axes"),
        numpy_helper.from_array(np.array([0.0], dtype=np.float32), "zero"),
    ]
    n = helper.make_node
    nodes = [
        n("Add", ["state", "one"], ["state_out"]),
        n("ReduceMean", ["state_out", "axes"], ["calls"], keepdims=1),  # [1,1,1,1]
        n("Add", ["calls", "one"], ["level"]),
        # events * 0 + level: the depth map has the events' shape
        n("Mul", ["events", "zero"], ["zeros"]),
        n("Add", ["zeros", "level"], ["depth"]),
    ]
    graph = helper.make_graph(nodes, "evsbox-depth-contract-test", inputs, outputs, init)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, out)


if __name__ == "__main__":
    kind, out = sys.argv[1], sys.argv[2]
    rest = [int(v) for v in sys.argv[3:]]
    {"tracker": tracker, "depth": depth}[kind](out, *rest)
