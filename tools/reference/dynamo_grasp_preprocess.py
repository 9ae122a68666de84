#!/usr/bin/env python3
"""Reference for `dynamo crop --mode original`: the DYNAMO-GRASP preprocessing, step for step.

A transcription (not a copy) of the input construction in the original repository's
training/inference/dynamo_grasp_policy.py (`inference.run_model` and `depth_to_point_cloud`,
MIT licence): background and out-of-bin depth fills, the 256 px window at the truncated mask
mean, and the window-centre principal point. Only numpy is needed.

    python3 tools/reference/dynamo_grasp_preprocess.py DEPTH.npy SEGMASK.npy TARGET_ID OUT.npy

writes the 4x256x256 float32 tensor (x, y, z, mask), channel-first as torch's ToTensor makes it.
tests/data/dynamo_grasp_single_original.npy was made from
../shared/data/dynamo-grasp-samples/single with target 49.
"""
import sys

import numpy as np

BIN_CROP_DIM = 256
BIN_BACK = 1.225
BACKGROUND_VALUE = 1.071
CROP_COORDS = [156, 346, 236, 431]
FX = 914.0148
FY = 914.0147  # as in the original code


def depth_to_point_cloud(depth_image):
    cx = depth_image.shape[1] / 2
    cy = depth_image.shape[0] / 2
    height, width = depth_image.shape
    x = np.linspace(0, width - 1, width)
    y = np.linspace(0, height - 1, height)
    x, y = np.meshgrid(x, y)
    z = depth_image
    return np.dstack(((x - cx) / FX * z, (y - cy) / FY * z, z))


def preprocess(depth_image, segmask, target):
    depth_image = depth_image.copy()
    segmask_numpy = np.zeros_like(segmask)
    segmask_numpy[segmask == target] = 1
    depth_mask = np.zeros_like(segmask)
    depth_mask[segmask != 0] = 1
    y, x = np.where(segmask_numpy == 1)
    center_x, center_y = np.mean(x), np.mean(y)
    half = int(BIN_CROP_DIM / 2)
    left, top = int(center_x) - half, int(center_y) - half
    right, bottom = int(center_x) + half, int(center_y) + half
    depth_image[depth_mask != 1] = BIN_BACK
    depth_image[: CROP_COORDS[0], :] = BACKGROUND_VALUE
    depth_image[:, : CROP_COORDS[2]] = BACKGROUND_VALUE
    depth_image[CROP_COORDS[1]:, :] = BACKGROUND_VALUE
    depth_image[:, CROP_COORDS[3]:] = BACKGROUND_VALUE
    depth_processed = depth_image[top:bottom, left:right]
    mask_processed = segmask_numpy[top:bottom, left:right]
    cloud = depth_to_point_cloud(depth_processed)
    data = np.concatenate((cloud, np.expand_dims(mask_processed, -1)), axis=-1).astype(np.double)
    return np.ascontiguousarray(np.transpose(data, (2, 0, 1))).astype(np.float32)


def main():
    depth = np.load(sys.argv[1])
    segmask = np.load(sys.argv[2])
    out = preprocess(depth, segmask, int(sys.argv[3]))
    np.save(sys.argv[4], out)
    print(f"wrote {sys.argv[4]} shape {out.shape} dtype {out.dtype}")


if __name__ == "__main__":
    main()
