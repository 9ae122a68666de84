#!/usr/bin/env python3
"""Tiny ONNX models for the inference stage's start-up checks (tests/data/models/).

    python3 -m pip install onnx && python3 tools/models/make_test_models.py tests/data/models

- affordance_1map.onnx:  1x4x256x256 -> 1x1x256x256, a 3x3 convolution on the mask channel
  followed by a sigmoid (a valid model: high inside the target, low outside);
- affordance_3maps.onnx: 1x4x256x256 -> 1x3x256x256 (affordance, roll, pitch);
- wrong_input.onnx:      declares a 1x3x256x256 input;
- wrong_output.onnx:     produces 1x2x128x128.
These are test fixtures, not grasp models: the learned DYNAMO-GRASP model is issue 7's.
"""
import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def conv_model(name, in_ch, out_ch, stride=1, path="."):
    w = np.zeros((out_ch, in_ch, 3, 3), dtype=np.float32)
    # Weight the last input channel (the target mask) so the output rises on the target.
    w[:, in_ch - 1, 1, 1] = 6.0
    b = np.full((out_ch,), -3.0, dtype=np.float32)
    size = 256 // stride
    nodes = [
        helper.make_node("Conv", ["input", "w", "b"], ["conv"], kernel_shape=[3, 3], pads=[1, 1, 1, 1], strides=[stride, stride]),
        helper.make_node("Sigmoid", ["conv"], ["affordance"]),
    ]
    graph = helper.make_graph(
        nodes,
        name,
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, in_ch, 256, 256])],
        [helper.make_tensor_value_info("affordance", TensorProto.FLOAT, [1, out_ch, size, size])],
        [numpy_helper.from_array(w, "w"), numpy_helper.from_array(b, "b")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], producer_name="dynamo-rt tests")
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, os.path.join(path, name + ".onnx"))


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else "tests/data/models"
    os.makedirs(out, exist_ok=True)
    conv_model("affordance_1map", 4, 1, path=out)
    conv_model("affordance_3maps", 4, 3, path=out)
    conv_model("wrong_input", 3, 1, path=out)
    conv_model("wrong_output", 4, 2, stride=2, path=out)
    print("wrote", sorted(os.listdir(out)))


if __name__ == "__main__":
    main()
