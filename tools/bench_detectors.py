#!/usr/bin/env python3
"""Benchmark: detector costs, single-threaded (cv2.setNumThreads(1), onnxruntime intra_op = 1).

Cases (medians over --repeats after warm-up; times are wall clock of one call):
  blob        BlobDetector with the thesis Table A.1 values on a rendered wall frame (textured wall with
              an illumination gradient, 12 blocks with a hole of 4-24 px, 40 hole-like distractors,
              sensor noise) at 1440x1080 (the thesis camera) and 640x480, and 1440x1080 with downscale
              0.5; once with a bright wall (grey 215, above all thresholds) and once mid-grey (180)
  pre         letterbox + tensor conversion of a 1440x1080 BGR frame for 320x320, 256x320 and 640x640
  post        decode + top-k + NMS + mapping back, on a 1 x 5 x 2100 output (320 input) with 100 or
              1000 candidates above the threshold, top-k cap at the candidate count or at 100;
              "scattered" candidates mostly survive NMS (one NMS round per kept box: the worst case),
              "clustered" ones sit around 20 objects (what a trained network emits)
  onnx        YoloDetector.find end to end (pre + inference + post) on the 1440x1080 frame, at 320x320,
              256x320 (4:3) and 640x640 input. Without --model the network is a YOLO-shaped stand-in
              built here with the `onnx` package: a strided 3x3-conv backbone (16-256 channels, SiLU)
              and a three-scale head giving 1 x 5 x N, about YOLOv8n's multiply-adds (4.4 G at 640),
              random weights. Its times say what the compute costs, not what a trained model detects.
              --model PATH times a real export instead (e.g. flightd/models/hole_yolo.onnx).

Prints a table, or with --json one JSON line.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2
import numpy as np

from flightd.log import configure_logging
from flightd.perception.blob import BlobConfig, BlobDetector
from flightd.perception.yolo import (
    ModelError,
    YoloConfig,
    YoloDetector,
    batched_nms,
    decode,
    input_tensor,
    letterbox_geometry,
    letterbox_image,
    to_detections,
)

SEED = 0
THESIS_HW_PX = (1080, 1440)
VGA_HW_PX = (480, 640)
# SimpleBlobDetector's cost depends on how many of its thresholds (50..190) cut through the wall's own
# grey levels: each such threshold turns texture and noise into thousands of contours.
BRIGHT_WALL_GREY = 215.0  # well exposed: the wall lies above every threshold
MID_WALL_GREY = 180.0  # darker exposure: the top thresholds cut the wall texture


def wall_frame(
    height_px: int, width_px: int, wall_grey: float = BRIGHT_WALL_GREY, seed: int = SEED
) -> np.ndarray:
    """A BGR wall like the thesis's: holes in blocks, hole-like dots and smudges, texture, noise."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.normal(0.0, 1.0, (height_px, width_px)).astype(np.float32), (0, 0), 3.0)
    tex = tex * np.float32(8.0 / float(tex.std()))
    yy, xx = np.mgrid[0:height_px, 0:width_px].astype(np.float32)
    grey = wall_grey + 20.0 * (xx / width_px - 0.5) - 12.0 * (yy / height_px - 0.5) + tex
    img = np.clip(grey, 0, 255).astype(np.uint8)
    scale = width_px / 1440.0
    shift = 4  # cv2 drawing with 4 fractional bits: sub-pixel centres and radii
    for _ in range(12):  # blocks with a hole each
        u, v = rng.uniform(0.1, 0.9) * width_px, rng.uniform(0.1, 0.9) * height_px
        half = rng.uniform(30, 60) * scale
        cv2.rectangle(img, (int(u - half), int(v - half)), (int(u + half), int(v + half)), 150, 2)
        r = rng.uniform(2.0, 12.0) * scale
        cv2.circle(img, (int(u * 16), int(v * 16)), max(16, int(r * 16)), 45, -1, cv2.LINE_AA, shift)
    for _ in range(40):  # distractors: dark dots, smudges, scratches
        u, v = rng.uniform(0, width_px), rng.uniform(0, height_px)
        axes = (max(1, int(rng.uniform(1, 10) * scale)), max(1, int(rng.uniform(1, 6) * scale)))
        cv2.ellipse(
            img,
            (int(u), int(v)),
            axes,
            rng.uniform(0, 180),
            0,
            360,
            int(rng.uniform(40, 140)),
            -1,
            cv2.LINE_AA,
        )
    noisy = img.astype(np.float32) + rng.normal(0.0, 3.0, img.shape).astype(np.float32)
    grey_u8 = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    return cv2.cvtColor(grey_u8, cv2.COLOR_GRAY2BGR)


def time_ms(fn: Callable[[], Any], repeats: int, warmup: int = 3) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) * 1e3)
    samples.sort()
    return {
        "median_ms": round(statistics.median(samples), 3),
        "p90_ms": round(samples[min(len(samples) - 1, int(0.9 * len(samples)))], 3),
    }


# --- cases -----------------------------------------------------------------------------------------


def bench_blob(repeats: int) -> list[dict[str, Any]]:
    rows = []
    for wall_name, wall_grey in (("bright", BRIGHT_WALL_GREY), ("mid-grey", MID_WALL_GREY)):
        for hw, downscale in ((THESIS_HW_PX, 1.0), (VGA_HW_PX, 1.0), (THESIS_HW_PX, 0.5)):
            frame = wall_frame(*hw, wall_grey=wall_grey)
            det = BlobDetector(BlobConfig(downscale=downscale))
            hits = len(det.find(frame))
            variant = f"{wall_name} wall ({wall_grey:g}), downscale {downscale:g}"
            row = {"case": "blob", "size": f"{hw[1]}x{hw[0]}", "variant": variant, "hits": hits}
            rows.append(row | time_ms(functools.partial(det.find, frame), repeats))
    return rows


def bench_pre(repeats: int) -> list[dict[str, Any]]:
    frame = wall_frame(*THESIS_HW_PX)
    rows = []
    for in_hw in ((320, 320), (256, 320), (640, 640)):
        box = letterbox_geometry(THESIS_HW_PX, in_hw)

        def run(box: Any = box) -> Any:
            return input_tensor(letterbox_image(frame, box))

        rows.append(
            {"case": "pre", "size": f"{in_hw[1]}x{in_hw[0]}", "variant": "1440x1080 in"}
            | time_ms(run, repeats)
        )
    return rows


def synthetic_output(n_anchors: int, n_candidates: int, clustered: bool, seed: int = SEED) -> np.ndarray:
    """1 x 5 x N: n_candidates anchors above the 0.25 threshold, the rest of the anchors below it."""
    rng = np.random.default_rng(seed)
    out = np.zeros((1, 5, n_anchors), np.float32)
    out[0, 0] = rng.uniform(0, 320, n_anchors)
    out[0, 1] = rng.uniform(0, 320, n_anchors)
    out[0, 2:4] = rng.uniform(4, 40, (2, n_anchors))
    out[0, 4] = rng.uniform(0.0, 0.2, n_anchors)
    idx = rng.choice(n_anchors, n_candidates, replace=False)
    if clustered:
        centres = rng.uniform(20, 300, (20, 2))
        which = rng.integers(0, 20, n_candidates)
        out[0, 0, idx] = centres[which, 0] + rng.normal(0, 1.5, n_candidates)
        out[0, 1, idx] = centres[which, 1] + rng.normal(0, 1.5, n_candidates)
        out[0, 2, idx] = out[0, 3, idx] = 16.0 + rng.normal(0, 1.0, n_candidates)
    else:
        out[0, 2, idx] = out[0, 3, idx] = rng.uniform(3, 8, n_candidates)
    out[0, 4, idx] = rng.uniform(0.3, 0.95, n_candidates)
    return out


def postprocess(out: np.ndarray, max_candidates: int) -> int:
    boxes, scores, cls = decode(out, 1, 0.25, max_candidates)
    keep = batched_nms(boxes, scores, cls, 0.7, 100)
    box = letterbox_geometry(THESIS_HW_PX, (320, 320))
    return len(to_detections(box.to_source(boxes[keep]), scores[keep], cls[keep], 1440, 1080))


def bench_post(repeats: int) -> list[dict[str, Any]]:
    rows = []
    for clustered in (False, True):
        for n, cap in ((100, 100), (1000, 1000), (1000, 100)):
            out = synthetic_output(2100, n, clustered)
            kept = postprocess(out, cap)
            row = {
                "case": "post",
                "size": "1x5x2100",
                "variant": f"{n} cand, top-k {cap}, {'clustered' if clustered else 'scattered'}",
                "hits": kept,
            }
            rows.append(row | time_ms(functools.partial(postprocess, out, cap), repeats))
    return rows


class _GraphBuilder:
    """Just enough of an ONNX graph builder for a YOLOv8-shaped network with random weights."""

    def __init__(self, seed: int) -> None:
        from onnx import helper, numpy_helper

        self.helper, self.numpy_helper = helper, numpy_helper
        self.rng = np.random.default_rng(seed)
        self.nodes: list[Any] = []
        self.inits: list[Any] = []
        self.macs = 0
        self._n = 0

    def name(self, prefix: str) -> str:
        self._n += 1
        return f"{prefix}{self._n}"

    def const(self, value: Any, dtype: Any = np.float32) -> str:
        n = self.name("k")
        self.inits.append(self.numpy_helper.from_array(np.asarray(value, dtype), n))
        return n

    def op(self, op_type: str, inputs: list[str], n_out: int = 1, **attrs: Any) -> Any:
        outs = [self.name(op_type.lower()) for _ in range(n_out)]
        self.nodes.append(self.helper.make_node(op_type, inputs, outs, **attrs))
        return outs[0] if n_out == 1 else outs

    def conv(
        self, x: str, cin: int, cout: int, hw: tuple[int, int], k: int = 1, stride: int = 1, act: bool = True
    ) -> str:
        """Conv (BatchNorm folded into its bias, as in an export) + SiLU; He-initialised weights."""
        w = self.rng.normal(0.0, (2.0 / (cin * k * k)) ** 0.5, (cout, cin, k, k))
        p = k // 2
        y = self.op(
            "Conv",
            [x, self.const(w), self.const(np.zeros(cout))],
            kernel_shape=[k, k],
            strides=[stride, stride],
            pads=[p, p, p, p],
        )
        self.macs += cin * cout * k * k * (hw[0] // stride) * (hw[1] // stride)
        return self.op("Mul", [y, self.op("Sigmoid", [y])]) if act else y

    def c2f(self, x: str, cin: int, cout: int, n: int, shortcut: bool, hw: tuple[int, int]) -> str:
        """CSP block of YOLOv8: 1x1 to 2c, split, n bottlenecks (two 3x3), concat all, 1x1 out."""
        c = cout // 2
        a, b = self.op("Split", [self.conv(x, cin, 2 * c, hw), self.const([c, c], np.int64)], 2, axis=1)
        parts = [a, b]
        for _ in range(n):
            y = self.conv(self.conv(parts[-1], c, c, hw, 3), c, c, hw, 3)
            parts.append(self.op("Add", [parts[-1], y]) if shortcut else y)
        return self.conv(self.op("Concat", parts, axis=1), (2 + n) * c, cout, hw)

    def sppf(self, x: str, cin: int, cout: int, hw: tuple[int, int]) -> str:
        y = [self.conv(x, cin, cin // 2, hw)]
        for _ in range(3):
            y.append(self.op("MaxPool", [y[-1]], kernel_shape=[5, 5], pads=[2, 2, 2, 2], strides=[1, 1]))
        return self.conv(self.op("Concat", y, axis=1), 2 * cin, cout, hw)

    def up(self, x: str) -> str:
        return self.op("Resize", [x, "", self.const([1.0, 1.0, 2.0, 2.0])], mode="nearest")


def yolo_like_model(path: Path, input_hw: tuple[int, int], num_classes: int = 1) -> float:
    """Write a YOLOv8n-shaped network for a static input (height, width); returns its multiply-adds in G.

    The layer plan follows the published YOLOv8n design (widths 16-256, C2f depths 1-2-2-1, SPPF,
    upsampling FPN + PAN neck, decoupled head with 16-bin DFL box regression, anchor decoding inside
    the graph, output 1 x (4 + C) x N); the weights are random (fixed seed), the class bias is -4.6 so
    that, as with a trained model on an empty wall, few anchors pass the confidence threshold.
    """
    from onnx import TensorProto, helper, save

    g = _GraphBuilder(SEED)
    h, w = input_hw
    hw = {s: (h // s, w // s) for s in (2, 4, 8, 16, 32)}
    x = g.conv("images", 3, 16, (h, w), 3, 2)
    x = g.c2f(g.conv(x, 16, 32, hw[2], 3, 2), 32, 32, 1, True, hw[4])
    p3 = g.c2f(g.conv(x, 32, 64, hw[4], 3, 2), 64, 64, 2, True, hw[8])
    p4 = g.c2f(g.conv(p3, 64, 128, hw[8], 3, 2), 128, 128, 2, True, hw[16])
    p5 = g.sppf(g.c2f(g.conv(p4, 128, 256, hw[16], 3, 2), 256, 256, 1, True, hw[32]), 256, 256, hw[32])
    n4 = g.c2f(g.op("Concat", [g.up(p5), p4], axis=1), 384, 128, 1, False, hw[16])
    o3 = g.c2f(g.op("Concat", [g.up(n4), p3], axis=1), 192, 64, 1, False, hw[8])
    o4 = g.c2f(g.op("Concat", [g.conv(o3, 64, 64, hw[8], 3, 2), n4], axis=1), 192, 128, 1, False, hw[16])
    o5 = g.c2f(g.op("Concat", [g.conv(o4, 128, 128, hw[16], 3, 2), p5], axis=1), 384, 256, 1, False, hw[32])
    reg_max, levels = 16, []
    anchors, strides = [], []
    for feat, ch, s in ((o3, 64, 8), (o4, 128, 16), (o5, 256, 32)):
        fh, fw = hw[s]
        box = g.conv(
            g.conv(g.conv(feat, ch, 64, hw[s], 3), 64, 64, hw[s], 3), 64, 4 * reg_max, hw[s], act=False
        )
        cls = g.conv(g.conv(feat, ch, 64, hw[s], 3), 64, 64, hw[s], 3)
        cls = g.op(
            "Conv",
            [
                cls,
                g.const(g.rng.normal(0, 0.01, (num_classes, 64, 1, 1))),
                g.const(np.full(num_classes, -4.6)),
            ],
        )
        g.macs += 64 * num_classes * fh * fw
        levels.append(
            g.op(
                "Reshape",
                [g.op("Concat", [box, cls], axis=1), g.const([1, 4 * reg_max + num_classes, -1], np.int64)],
            )
        )
        gy, gx = np.mgrid[0:fh, 0:fw]
        anchors.append(np.stack([gx.ravel() + 0.5, gy.ravel() + 0.5]))
        strides.append(np.full(fh * fw, float(s)))
    y = g.op("Concat", levels, axis=2)
    box, cls = g.op("Split", [y, g.const([4 * reg_max, num_classes], np.int64)], 2, axis=1)
    # DFL: expected value of a 16-bin distribution per side -> distances (left, top, right, bottom).
    bins = g.op("Softmax", [g.op("Reshape", [box, g.const([1, 4, reg_max, -1], np.int64)])], axis=2)
    weighted = g.op("Mul", [bins, g.const(np.arange(reg_max, dtype=np.float32).reshape(1, 1, reg_max, 1))])
    dist = g.op("ReduceSum", [weighted, g.const([2], np.int64)], keepdims=0)
    lt, rb = g.op("Split", [dist, g.const([2, 2], np.int64)], 2, axis=1)
    anchor = g.const(np.concatenate(anchors, axis=1)[None])
    x1y1, x2y2 = g.op("Sub", [anchor, lt]), g.op("Add", [anchor, rb])
    cxcy = g.op("Mul", [g.op("Add", [x1y1, x2y2]), g.const(0.5)])
    xywh = g.op("Concat", [cxcy, g.op("Sub", [x2y2, x1y1])], axis=1)
    boxes = g.op("Mul", [xywh, g.const(np.concatenate(strides)[None, None])])
    g.nodes.append(helper.make_node("Concat", [boxes, g.op("Sigmoid", [cls])], ["output0"], axis=1))
    n_anchors = sum(a.shape[1] for a in anchors)
    graph = helper.make_graph(
        g.nodes,
        "yolov8n_like",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, h, w])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 4 + num_classes, n_anchors])],
        initializer=g.inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    names = {i: "hole" if i == 0 else f"class{i}" for i in range(num_classes)}
    helper.set_model_props(
        model, {"names": repr(names), "stride": "32", "task": "detect", "imgsz": repr([h, w])}
    )
    save(model, str(path))
    return g.macs / 1e9


def bench_onnx(repeats: int, model: str | None) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    frame = wall_frame(*THESIS_HW_PX)
    notes: dict[str, Any] = {}
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for in_hw in ((320, 320), (256, 320), (640, 640)):
            size = f"{in_hw[1]}x{in_hw[0]}"
            if model is None:
                path = Path(tmp) / f"yolo_like_{size}.onnx"
                try:
                    gmacs = yolo_like_model(path, in_hw)
                except ImportError:
                    notes["onnx"] = "skipped: building the stand-in needs the `onnx` package; pass --model"
                    return [], notes
                notes["model"] = "YOLOv8n-shaped stand-in (random weights)"
                variant = f"end to end, stand-in {gmacs:.2f} GMAC"
                cfg = YoloConfig(model_path=str(path))
            else:
                notes["model"] = model
                variant = "end to end"
                cfg = YoloConfig(model_path=model, input_size_px=in_hw)
            try:
                det = YoloDetector(cfg)
            except ModelError as e:  # a static export has one input size; the others do not apply
                if "differs from the model's static input" not in str(e):
                    raise
                continue
            notes["provider"] = det.info.provider
            hits = len(det.find(frame))
            row = {"case": "onnx", "size": size, "variant": variant + ", 1440x1080 in", "hits": hits}
            rows.append(row | time_ms(functools.partial(det.find, frame), repeats))
        if not rows and model is not None:  # a static export of another size: time its own size
            det = YoloDetector(YoloConfig(model_path=model))
            h, w = det.info.input_hw_px
            notes["provider"] = det.info.provider
            row = {"case": "onnx", "size": f"{w}x{h}", "variant": "end to end, 1440x1080 in"}
            rows.append(row | time_ms(functools.partial(det.find, frame), repeats))
    return rows, notes


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=50, help="timed calls per case; medians are reported")
    ap.add_argument("--cases", default="blob,pre,post,onnx")
    ap.add_argument("--model", default=None, help="a YOLOv8/11 ONNX export to time instead of the stand-in")
    ap.add_argument("--save-model", default=None, help="also write the 320x320 stand-in network to this path")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    configure_logging("warning", json=False)  # to stderr: stdout carries only the table or the JSON line
    cv2.setNumThreads(1)  # the daemon's setting: one OpenCV thread beside the control loop
    cases = args.cases.split(",")
    rows: list[dict[str, Any]] = []
    notes: dict[str, Any] = {}
    if args.save_model:
        notes["saved_stand_in"] = args.save_model
        yolo_like_model(Path(args.save_model), (320, 320))
    if "blob" in cases:
        rows += bench_blob(args.repeats)
    if "pre" in cases:
        rows += bench_pre(args.repeats)
    if "post" in cases:
        rows += bench_post(args.repeats)
    if "onnx" in cases:
        try:
            onnx_rows, onnx_notes = bench_onnx(max(5, args.repeats // 2), args.model)
        except ModelError as e:
            print(f"bench_detectors: {e}", file=sys.stderr)
            return 2
        rows += onnx_rows
        notes |= onnx_notes
    import onnxruntime as ort

    meta = {
        "bench": "detectors",
        "repeats": args.repeats,
        "cv2_threads": cv2.getNumThreads(),
        "ort_intra_op_threads": YoloConfig().intra_op_num_threads,
        "opencv": cv2.__version__,
        "onnxruntime": ort.__version__,
    } | notes
    if args.json:
        print(json.dumps(meta | {"results": rows}))
        return 0
    print(
        f"\ndetector costs, single-threaded, medians of {args.repeats} calls ({', '.join(f'{k}={v}' for k, v in notes.items())})"
    )
    print(f"{'case':<6} {'size':<10} {'variant':<44} {'median ms':>10} {'p90 ms':>8} {'hits':>5}")
    for r in rows:
        print(
            f"{r['case']:<6} {r['size']:<10} {r['variant']:<44} {r['median_ms']:>10} {r['p90_ms']:>8} {r.get('hits', ''):>5}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
