"""Time one ONNX model under onnxruntime (CPU); prints {"p50_us", "p99_us", "max_us",
"samples_us"} as JSON (samples_us: every timed run, so a caller can pool several calls).

Called by `dynamo bench infer` so tract and onnxruntime are measured in the same run.
"""

import argparse
import json
import time

import numpy as np
import onnxruntime as ort


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    channels = sess.get_inputs()[0].shape[1]
    x = np.zeros((1, channels if isinstance(channels, int) else 4, 256, 256), np.float32)
    x[:, 2] = 0.5
    for _ in range(3):
        sess.run(None, {name: x})
    times = []
    for _ in range(a.iterations):
        t = time.perf_counter_ns()
        sess.run(None, {name: x})
        times.append((time.perf_counter_ns() - t) / 1000.0)
    print(json.dumps({
        "p50_us": float(np.percentile(times, 50)),
        "p99_us": float(np.percentile(times, 99)),
        "max_us": float(np.max(times)),
        "samples_us": [float(t) for t in times],
    }))


if __name__ == "__main__":
    main()
