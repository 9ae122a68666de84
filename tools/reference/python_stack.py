#!/usr/bin/env python3
"""The Python stack a user would otherwise run, timed per frame: the side of
`dynamo bench pipeline --vs-python` that is not ours.

Per frame, in one thread, on arrays already in memory:
  crop      the original DYNAMO-GRASP preprocessing in numpy (dynamo_grasp_preprocess.py);
  infer     onnxruntime, CPU, `--threads` intra-op threads, the same ONNX file;
  cluster   the original post-processing: map x mask, the argmax below 0.7, else sklearn
            DBSCAN (eps 1.5 px, min_samples 5) over the cells >= 0.9, clusters ranked by mean
            score, each cluster's mean cell; then per candidate minus the surface normal from
            a numpy SVD plane fit over the target points within the normal radius (what our
            cluster stage does besides, the seal score, is not done here);
  ik        ur-analytic-ik for the best candidate's tool pose (z along v), the solution
            closest to the observation pose.

    python3 tools/reference/python_stack.py --spec spec.json --frames 300 [--rate-hz 30]

`--rate-hz` paces the loop as a camera delivers frames (the bench passes the pipeline's
camera rate: both sides then sleep between frames, which on a shared VM costs the next
frame's inference its warm caches); without it the frames run back to back.

spec.json (written by `dynamo bench pipeline`): depth (.npy, metres), segmask (.npy), target,
model (.onnx), fx, fy, camera_in_base (4x4, row-major 16), tcp_m, q0 (6), argmax_below,
threshold, eps_px, min_samples, max_candidates, normal_radius_m; optionally tensor_npy and
map_npy (the pipeline's own 4x256x256 tensor and 256x256 map of the frame: the cluster step is
then timed on them too, the same input as our cluster stage).

Prints one JSON object: per-stage and end-to-end p50/p99/max in microseconds, and the first
frame's candidates (cells and approach) for the caller to compare with its own.
Needs numpy, onnxruntime, scikit-learn, ur-analytic-ik (tools/reference/requirements.txt).
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dynamo_grasp_preprocess import preprocess  # noqa: E402


def cluster_step(tensor, aff, spec, dbscan_cls):
    """Candidate cells (row, col) and approach vectors, as the original post-processing."""
    mask = tensor[3]
    m = aff * mask
    top = float(m.max())
    if top <= 0.0:
        return []
    if top < spec["argmax_below"]:
        r, c = np.unravel_index(int(np.argmax(m)), m.shape)
        cells = [(int(r), int(c))]
    else:
        ys, xs = np.nonzero(m >= spec["threshold"])
        pts = np.stack([ys, xs], axis=1)
        labels = (
            dbscan_cls(eps=spec["eps_px"], min_samples=spec["min_samples"]).fit(pts).labels_
            if len(pts)
            else np.zeros(0, dtype=np.int64)
        )
        ranked = []
        for k in sorted(set(labels.tolist()) - {-1}):
            sel = labels == k
            score = float(m[ys[sel], xs[sel]].mean())
            mean = pts[sel].mean(axis=0).astype(np.int16)
            ranked.append((-score, k, (int(mean[0]), int(mean[1]))))
        ranked.sort()
        cells = [c for _, _, c in ranked]
        if not cells:
            ys, xs = np.nonzero(m == top)
            cells = [(int(ys.mean()), int(xs.mean()))]
    out = []
    xyz = tensor[:3]
    r_m = spec["normal_radius_m"]
    for r, c in cells[: spec["max_candidates"]]:
        p = xyz[:, r, c]
        # Points of the target within the normal radius (a window wide enough for it).
        span = 24
        r0, r1, c0, c1 = max(r - span, 0), min(r + span + 1, 256), max(c - span, 0), min(c + span + 1, 256)
        win = xyz[:, r0:r1, c0:c1].reshape(3, -1).T
        wm = mask[r0:r1, c0:c1].reshape(-1) > 0.5
        pts = win[wm]
        pts = pts[np.linalg.norm(pts - p, axis=1) <= r_m]
        if len(pts) < 3:
            continue
        centred = pts - pts.mean(axis=0)
        normal = np.linalg.svd(centred, full_matrices=False)[2][2]
        if normal[2] > 0:  # towards the camera (camera z looks into the scene)
            normal = -normal
        out.append({"cell": [r, c], "p": p.tolist(), "v": (-normal).tolist()})
    return out


def tool_pose(p_cam, v_cam, camera_in_base):
    """4x4 pose of the TCP in the base frame: z along the approach v, at p."""
    rot = camera_in_base[:3, :3]
    p = rot @ p_cam + camera_in_base[:3, 3]
    z = rot @ v_cam
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, y, z, p
    return t


def summary(samples_us):
    a = np.asarray(samples_us, dtype=np.float64)
    return {
        "count": int(a.size),
        "p50_us": float(np.percentile(a, 50)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spec", required=True, type=Path)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rate-hz", type=float, default=0.0,
                    help="start a frame every 1/rate seconds, as a camera would deliver them "
                         "(the pipeline's replay is paced so); 0 = back to back")
    a = ap.parse_args()
    try:
        import onnxruntime as ort
        import ur_analytic_ik
        from sklearn.cluster import DBSCAN
    except ImportError as e:
        print(json.dumps({"error": f"missing Python package: {e.name} (pip install -r tools/reference/requirements.txt)"}))
        return 3
    spec = json.loads(a.spec.read_text())
    depth = np.load(spec["depth"]).astype(np.float64)
    segmask = np.load(spec["segmask"])
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(spec["model"], so, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    cam = np.asarray(spec["camera_in_base"], dtype=np.float64).reshape(4, 4)
    tcp = np.eye(4)
    tcp[2, 3] = spec["tcp_m"]
    q0 = [float(q) for q in spec["q0"]]
    ik = ur_analytic_ik.ur16e

    stages = {"crop": [], "infer": [], "cluster": [], "ik": []}
    e2e = []
    first = None
    period_ns = int(1e9 / a.rate_hz) if a.rate_hz > 0 else 0
    start_ns = time.perf_counter_ns()
    for i in range(a.warmup + a.frames):
        if period_ns:
            # Wait for the frame's arrival time, as a loop reading a camera does.
            ahead_ns = start_ns + i * period_ns - time.perf_counter_ns()
            if ahead_ns > 0:
                time.sleep(ahead_ns / 1e9)
        t0 = time.perf_counter_ns()
        tensor = preprocess(depth, segmask, spec["target"])
        t1 = time.perf_counter_ns()
        aff = sess.run(None, {name: tensor[None]})[0][0, 0]
        t2 = time.perf_counter_ns()
        cands = cluster_step(tensor, aff, spec, DBSCAN)
        t3 = time.perf_counter_ns()
        solution = None
        if cands:
            pose = tool_pose(np.asarray(cands[0]["p"]), np.asarray(cands[0]["v"]), cam)
            sols = ik.inverse_kinematics_closest_with_tcp(pose, tcp, *q0)
            solution = sols[0].tolist() if sols else None
        t4 = time.perf_counter_ns()
        if i < a.warmup:
            if first is None:
                first = {"candidates": cands, "ik": solution}
            continue
        for k, (s, e) in zip(stages, [(t0, t1), (t1, t2), (t2, t3), (t3, t4)]):
            stages[k].append((e - s) / 1000.0)
        e2e.append((t4 - t0) / 1000.0)
    # The cluster step once more on the pipeline's own tensor and map (same input as our
    # cluster stage), when the spec names them.
    same_maps = None
    if spec.get("tensor_npy") and spec.get("map_npy"):
        t_ours = np.load(spec["tensor_npy"]).astype(np.float32)
        m_ours = np.load(spec["map_npy"]).astype(np.float32)
        times = []
        for i in range(a.warmup + a.frames):
            t0 = time.perf_counter_ns()
            c = cluster_step(t_ours, m_ours, spec, DBSCAN)
            if i >= a.warmup:
                times.append((time.perf_counter_ns() - t0) / 1000.0)
        same_maps = {"latency": summary(times), "candidates": c}
    print(json.dumps({
        "stages": {k: summary(v) for k, v in stages.items()},
        "cluster_on_pipeline_maps": same_maps,
        "end_to_end": summary(e2e),
        "first_frame": first,
        "threads": a.threads,
        "rate_hz": a.rate_hz,
        "versions": {"numpy": np.__version__, "onnxruntime": ort.__version__},
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
