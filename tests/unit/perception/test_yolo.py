"""ONNX YOLO detector: letterbox geometry and its exact inverse, decoding of both output layouts,
top-k before NMS, NMS against a plain reference, and real onnxruntime sessions on tiny models built
here with the `onnx` package (a fixed-output model with known boxes, and an input-dependent model that
puts a box on the brightest pixel), plus the construction errors a user's own export can hit.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from flightd.perception.yolo import (
    MATRIX_NMS_MAX_BOXES,
    PAD_GREY,
    Letterbox,
    ModelError,
    YoloConfig,
    YoloDetector,
    batched_nms,
    bgr_u8,
    decode,
    letterbox_geometry,
    letterbox_image,
    nms,
    output_layout,
    parse_imgsz,
    parse_names,
    to_detections,
)
from flightd.schema import ConfigError, load

# --- helpers ---------------------------------------------------------------------------------------


def yolo_tensor(
    rows: list[tuple[float, ...]], num_classes: int, layout: str = "channels_first"
) -> np.ndarray:
    """Rows (cx, cy, w, h, score_0 .. score_C-1) -> 1 x (4+C) x N (or 1 x N x (4+C))."""
    a = np.asarray(rows, dtype=np.float32).reshape(-1, 4 + num_classes)
    return a.T[None].copy() if layout == "channels_first" else a[None].copy()


def iou(a: np.ndarray, b: np.ndarray) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def reference_nms(boxes: np.ndarray, scores: np.ndarray, thr: float) -> list[int]:
    """Textbook greedy NMS, one pair at a time."""
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    keep: list[int] = []
    for i in order:
        if all(iou(boxes[i], boxes[k]) <= thr for k in keep):
            keep.append(i)
    return keep


# --- ONNX model builders (need the `onnx` package) -------------------------------------------------


@pytest.fixture
def onnx_pkg() -> Any:
    return pytest.importorskip("onnx")


def save_model(
    path: Path,
    nodes: list[Any],
    inputs: list[Any],
    outputs: list[Any],
    metadata: dict[str, str] | None = None,
) -> Path:
    import onnx
    from onnx import helper

    graph = helper.make_graph(nodes, "test", inputs, outputs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    if metadata:
        helper.set_model_props(model, metadata)
    onnx.checker.check_model(model)
    path.write_bytes(model.SerializeToString())
    return path


def fixed_output_model(
    path: Path,
    output: np.ndarray,
    input_shape: list[Any] | None = None,
    metadata: dict[str, str] | None = None,
    input_type: str = "float",
) -> Path:
    """A model that ignores its image and always returns `output` (its dtype is the output's)."""
    from onnx import TensorProto, helper, numpy_helper

    elem = {"float": TensorProto.FLOAT, "float16": TensorProto.FLOAT16, "uint8": TensorProto.UINT8}[
        input_type
    ]
    out_elem = TensorProto.FLOAT16 if output.dtype == np.float16 else TensorProto.FLOAT
    x = helper.make_tensor_value_info("images", elem, input_shape or [1, 3, 320, 320])
    y = helper.make_tensor_value_info("output0", out_elem, list(output.shape))
    node = helper.make_node("Constant", [], ["output0"], value=numpy_helper.from_array(output))
    return save_model(path, [node], [x], [y], metadata)


HOLE = {"names": "{0: 'hole'}", "stride": "32", "task": "detect"}  # what an ultralytics export carries


def brightest_pixel_model(
    path: Path,
    box_px: float,
    extra_rows: list[tuple[float, float, float, float, float]],
    input_hw: tuple[Any, Any] = (320, 320),
    transposed: bool = False,
    metadata: dict[str, str] | None = HOLE,
) -> Path:
    """One class. Anchor 0: a box_px square centred on the brightest pixel (sum of channels) with score
    0.9; then `extra_rows` (cx, cy, w, h, score) as fixed anchors. Works with dynamic H, W too."""
    from onnx import TensorProto, helper, numpy_helper

    def const(name: str, value: Any, dtype: Any = np.float32) -> Any:
        return helper.make_node(
            "Constant", [], [name], value=numpy_helper.from_array(np.asarray(value, dtype), name)
        )

    extra = np.asarray(extra_rows, np.float32).reshape(-1, 5).T  # (5, K)
    nodes = [
        const("axes_c", [1], np.int64),
        helper.make_node("ReduceSum", ["images", "axes_c"], ["sum"], keepdims=0),  # 1 x H x W
        helper.make_node("Shape", ["images"], ["shape"]),
        const("i3", 3, np.int64),
        helper.make_node("Gather", ["shape", "i3"], ["width"], axis=0),  # scalar W
        const("flat_shape", [1, -1], np.int64),
        helper.make_node("Reshape", ["sum", "flat_shape"], ["flat"]),
        helper.make_node("ArgMax", ["flat"], ["idx"], axis=1, keepdims=0),  # [1], first maximum
        helper.make_node("Div", ["idx", "width"], ["row"]),  # integer division
        helper.make_node("Mul", ["row", "width"], ["row_start"]),
        helper.make_node("Sub", ["idx", "row_start"], ["col"]),
        helper.make_node("Cast", ["col"], ["colf"], to=TensorProto.FLOAT),
        helper.make_node("Cast", ["row"], ["rowf"], to=TensorProto.FLOAT),
        const("half", [0.5]),
        helper.make_node("Add", ["colf", "half"], ["cx"]),  # centre of that pixel, continuous coords
        helper.make_node("Add", ["rowf", "half"], ["cy"]),
        const("wh_score", [box_px, box_px, 0.9]),
        helper.make_node("Concat", ["cx", "cy", "wh_score"], ["row0"], axis=0),  # [5]
        const("ax1", [1], np.int64),
        helper.make_node("Unsqueeze", ["row0", "ax1"], ["col0"]),  # [5, 1]
        const("extra", extra),
        helper.make_node("Concat", ["col0", "extra"], ["cf"], axis=1),  # [5, 1 + K]
        const("ax0", [0], np.int64),
    ]
    n = 1 + extra.shape[1]
    if transposed:
        nodes += [
            helper.make_node("Transpose", ["cf"], ["t"], perm=[1, 0]),
            helper.make_node("Unsqueeze", ["t", "ax0"], ["output0"]),
        ]
        out_shape = [1, n, 5]
    else:
        nodes.append(helper.make_node("Unsqueeze", ["cf", "ax0"], ["output0"]))
        out_shape = [1, 5, n]
    x = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, *input_hw])
    y = helper.make_tensor_value_info("output0", TensorProto.FLOAT, out_shape)
    return save_model(path, nodes, [x], [y], metadata)


def bright_spot(src_hw: tuple[int, int], u: float, v: float, sigma_px: float) -> np.ndarray:
    """Black BGR frame with a Gaussian spot peaking at (u, v): a unique brightest pixel after resizing."""
    yy, xx = np.mgrid[0 : src_hw[0], 0 : src_hw[1]]
    spot = 255.0 * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2.0 * sigma_px**2))
    return np.repeat(np.rint(spot).astype(np.uint8)[:, :, None], 3, axis=2)


def detector(path: Path, **config: Any) -> YoloDetector:
    return YoloDetector(YoloConfig(model_path=str(path), **config))


# --- letterbox -------------------------------------------------------------------------------------


def test_letterbox_of_the_thesis_camera_frame() -> None:
    # 1440x1080 (4:3) into 320x320: scale 2/9, 320x240 resized, 40 px bars top and bottom
    box = letterbox_geometry((1080, 1440), (320, 320))
    assert (box.resized_w_px, box.resized_h_px, box.pad_left_px, box.pad_top_px) == (320, 240, 0, 40)
    # rect mode pads only to the stride: 256x320, the cheaper input of DESIGN's cost table
    rect = letterbox_geometry((1080, 1440), (320, 320), rect=True)
    assert (rect.input_h_px, rect.input_w_px, rect.pad_top_px) == (256, 320, 8)


def test_letterbox_odd_padding_puts_the_extra_pixel_bottom_right() -> None:
    box = letterbox_geometry((100, 317), (320, 320))  # resized 320 x 101, 219 px of padding
    assert box.resized_h_px == 101
    assert box.pad_top_px == 109
    assert box.input_h_px - box.resized_h_px - box.pad_top_px == 110


sizes = st.integers(min_value=1, max_value=4000)
input_sides = st.integers(min_value=1, max_value=40).map(lambda k: 32 * k)


@given(src_h=sizes, src_w=sizes, in_h=input_sides, in_w=input_sides, rect=st.booleans())
@settings(max_examples=300, deadline=None)
def test_letterbox_geometry_properties(src_h: int, src_w: int, in_h: int, in_w: int, rect: bool) -> None:
    box = letterbox_geometry((src_h, src_w), (in_h, in_w), 32, rect)
    right = box.input_w_px - box.resized_w_px - box.pad_left_px
    bottom = box.input_h_px - box.resized_h_px - box.pad_top_px
    assert min(box.pad_left_px, box.pad_top_px, right, bottom) >= 0
    assert abs(box.pad_left_px - right) <= 1 and abs(box.pad_top_px - bottom) <= 1
    assert box.input_w_px <= in_w and box.input_h_px <= in_h
    if rect:
        assert box.input_w_px % 32 == 0 and box.input_h_px % 32 == 0
    else:
        assert (box.input_w_px, box.input_h_px) == (in_w, in_h)
    # aspect kept: one side fills the input, the other is the rounded proportional length
    r = min(in_h / src_h, in_w / src_w)
    assert abs(box.resized_w_px - src_w * r) <= 0.5 + 1e-9 or box.resized_w_px == 1
    assert abs(box.resized_h_px - src_h * r) <= 0.5 + 1e-9 or box.resized_h_px == 1
    assert (
        box.resized_w_px == in_w or box.resized_h_px == in_h or min(box.resized_w_px, box.resized_h_px) == 1
    )
    # the source image's corners land on the resized region's corners, exactly
    corners = box.to_input([0.0, 0.0, src_w, src_h])[0]
    expected = [
        box.pad_left_px,
        box.pad_top_px,
        box.pad_left_px + box.resized_w_px,
        box.pad_top_px + box.resized_h_px,
    ]
    np.testing.assert_allclose(corners, expected, rtol=0, atol=1e-9)


@given(
    src_h=sizes,
    src_w=sizes,
    in_hw=st.sampled_from([(320, 320), (640, 640), (256, 320), (480, 640), (384, 224)]),
    rect=st.booleans(),
    data=st.data(),
)
@settings(max_examples=300, deadline=None)
def test_letterbox_inverse_is_exact(
    src_h: int, src_w: int, in_hw: tuple[int, int], rect: bool, data: Any
) -> None:
    box = letterbox_geometry((src_h, src_w), in_hw, 32, rect)
    xs = data.draw(st.lists(st.floats(-src_w, 2 * src_w, allow_nan=False), min_size=2, max_size=2))
    ys = data.draw(st.lists(st.floats(-src_h, 2 * src_h, allow_nan=False), min_size=2, max_size=2))
    b = np.array([[min(xs), min(ys), max(xs), max(ys)]])
    np.testing.assert_allclose(box.to_source(box.to_input(b)), b, rtol=1e-12, atol=1e-9)


@given(
    src_hw=st.tuples(st.integers(40, 700), st.integers(40, 700)),
    in_hw=st.sampled_from([(320, 320), (256, 320), (160, 224)]),
    frac=st.tuples(*[st.floats(0.1, 0.4)] * 2, *[st.floats(0.6, 0.9)] * 2),
)
@settings(max_examples=60, deadline=None)
def test_letterbox_image_content_matches_its_geometry(
    src_hw: tuple[int, int], in_hw: tuple[int, int], frac: tuple[float, float, float, float]
) -> None:
    """A bright rectangle lands where to_input() says (within a pixel of resampling), pads are 114."""
    h, w = src_hw
    x0, y0, x1, y1 = round(frac[0] * w), round(frac[1] * h), round(frac[2] * w), round(frac[3] * h)
    src = np.zeros((h, w, 3), np.uint8)
    src[y0:y1, x0:x1] = 255  # covers continuous [x0, x1) x [y0, y1)
    box = letterbox_geometry((h, w), in_hw)
    lb = letterbox_image(src, box)
    assert lb.shape == (box.input_h_px, box.input_w_px, 3)
    assert (lb[: box.pad_top_px] == PAD_GREY).all() and (
        lb[box.pad_top_px + box.resized_h_px :] == PAD_GREY
    ).all()
    assert (lb[:, : box.pad_left_px] == PAD_GREY).all()
    assert (lb[:, box.pad_left_px + box.resized_w_px :] == PAD_GREY).all()
    bright = np.argwhere(lb[:, :, 0] > 127)
    ex0, ey0, ex1, ey1 = box.to_input([x0, y0, x1, y1])[0]
    assert abs(bright[:, 1].min() - ex0) <= 1.0 and abs(bright[:, 1].max() + 1 - ex1) <= 1.0
    assert abs(bright[:, 0].min() - ey0) <= 1.0 and abs(bright[:, 0].max() + 1 - ey1) <= 1.0


def test_letterbox_rejects_empty_sizes() -> None:
    with pytest.raises(ValueError, match="positive sizes"):
        letterbox_geometry((0, 640), (320, 320))


# --- decode ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("layout", ["channels_first", "channels_last"])
def test_decode_reads_boxes_and_scores_in_both_layouts(layout: str) -> None:
    rows = [
        (100.0, 50.0, 20.0, 10.0, 0.10, 0.90, 0.05),  # class 1, 0.90
        (200.0, 80.0, 8.0, 30.0, 0.60, 0.20, 0.30),  # class 0, 0.60
        (10.0, 10.0, 4.0, 4.0, 0.01, 0.02, 0.24),  # below 0.25
        (300.0, 300.0, 50.0, 50.0, 0.00, 0.00, 0.70),  # class 2, 0.70
    ]
    out = yolo_tensor(rows, 3, layout)
    assert output_layout(out.shape, 3) == layout
    boxes, scores, cls = decode(out, 3, 0.25, 100)
    np.testing.assert_allclose(scores, [0.90, 0.70, 0.60], rtol=1e-6)
    assert cls.tolist() == [1, 2, 0]
    np.testing.assert_allclose(boxes[0], [90.0, 45.0, 110.0, 55.0])
    np.testing.assert_allclose(boxes[1], [275.0, 275.0, 325.0, 325.0])
    np.testing.assert_allclose(boxes[2], [196.0, 65.0, 204.0, 95.0])


def test_decode_class_filter_counts_only_target_classes() -> None:
    rows = [(100.0, 50.0, 20.0, 10.0, 0.10, 0.90, 0.50), (200.0, 80.0, 8.0, 30.0, 0.95, 0.20, 0.10)]
    _, scores, cls = decode(yolo_tensor(rows, 3), 3, 0.25, 100, class_ids=(0, 2))
    # anchor 0's best target class is 2 (0.50), not its overall best 1; anchor 1 keeps class 0
    assert cls.tolist() == [0, 2]
    np.testing.assert_allclose(scores, [0.95, 0.50], rtol=1e-6)
    _, _, only2 = decode(yolo_tensor(rows, 3), 3, 0.25, 100, class_ids=(2,))
    assert only2.tolist() == [2]


def test_decode_keeps_only_the_top_k_candidates() -> None:
    rng = np.random.default_rng(0)
    n = 1000
    scores_in = rng.permutation(np.linspace(0.3, 0.99, n)).astype(np.float32)
    rows = [(float(i), 10.0, 4.0, 4.0, float(s)) for i, s in enumerate(scores_in)]
    boxes, scores, _ = decode(yolo_tensor(rows, 1), 1, 0.25, 100)
    assert scores.size == 100
    np.testing.assert_allclose(scores, np.sort(scores_in)[::-1][:100], rtol=1e-6)
    # each kept box still belongs to its own score
    anchors = (boxes[:, 0] + 2.0).astype(int)
    np.testing.assert_allclose(scores_in[anchors], scores, rtol=1e-6)


def test_decode_drops_nan_scores_and_non_finite_boxes() -> None:
    rows = [
        (10.0, 10.0, 4.0, 4.0, math.nan),
        (math.nan, 10.0, 4.0, 4.0, 0.9),
        (20.0, math.inf, 4.0, 4.0, 0.9),
        (30.0, 30.0, 4.0, 4.0, 0.8),
    ]
    boxes, scores, _ = decode(yolo_tensor(rows, 1), 1, 0.25, 100)
    assert scores.tolist() == pytest.approx([0.8])
    assert np.isfinite(boxes).all()


def test_decode_of_an_empty_or_silent_output() -> None:
    for out in (np.zeros((1, 5, 0), np.float32), np.zeros((1, 5, 2100), np.float32)):
        boxes, scores, cls = decode(out, 1, 0.25, 100)
        assert boxes.shape == (0, 4) and scores.shape == (0,) and cls.shape == (0,)


@pytest.mark.parametrize(
    ("shape", "classes", "match"),
    [
        ((1, 7, 2100), 1, r"matches neither 1 x 5 x N nor 1 x N x 5"),
        ((1, 300, 6), 1, r"matches neither 1 x 5 x N nor 1 x N x 5"),  # an NMS-inside export
        ((2, 5, 2100), 1, "batch 1"),
        ((5, 2100), 1, "batch 1"),
    ],
)
def test_output_layout_refuses_other_shapes(shape: tuple[int, ...], classes: int, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        output_layout(shape, classes)


def test_square_output_prefers_the_ultralytics_layout() -> None:
    assert output_layout((1, 5, 5), 1) == "channels_first"


@given(
    rows=st.lists(
        st.tuples(
            st.floats(0, 640),
            st.floats(0, 640),
            st.floats(1, 200),
            st.floats(1, 200),
            st.floats(0.0, 1.0),
            st.floats(0.0, 1.0),
        ),
        min_size=1,
        max_size=60,
    ),
    layout=st.sampled_from(["channels_first", "channels_last"]),
)
@settings(max_examples=100, deadline=None)
def test_decode_matches_a_row_by_row_reading(rows: list[tuple[float, ...]], layout: str) -> None:
    assume(len(rows) != 6)  # N == 4 + C is ambiguous; the ultralytics layout wins (tested above)
    out = yolo_tensor(rows, 2, layout)
    boxes, scores, cls = decode(out, 2, 0.25, 1000)
    a = out[0].T if layout == "channels_first" else out[0]
    expected = []
    for i, (cx, cy, w, h, s0, s1) in enumerate(a.astype(np.float64)):
        s, c = (s0, 0) if s0 >= s1 else (s1, 1)
        if s > 0.25:
            expected.append((-np.float32(s), i, [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], c))
    expected.sort(key=lambda e: (e[0], e[1]))
    assert cls.tolist() == [e[3] for e in expected]
    np.testing.assert_allclose(scores, [-e[0] for e in expected], rtol=1e-6)
    np.testing.assert_allclose(
        boxes.reshape(-1, 4), np.array([e[2] for e in expected]).reshape(-1, 4), atol=1e-4
    )


# --- NMS -------------------------------------------------------------------------------------------


def test_nms_suppresses_overlaps_above_the_threshold_only() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [5, 0, 15, 10], [50, 50, 60, 60]], float)
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    # IoU(0,1) = 90/110 = 0.82, IoU(0,2) = 50/150 = 0.33, IoU(1,2) = 60/140 = 0.43
    assert nms(boxes, scores, 0.7).tolist() == [0, 2, 3]
    assert nms(boxes, scores, 0.3).tolist() == [0, 3]
    assert nms(boxes, scores, 0.9).tolist() == [0, 1, 2, 3]
    assert nms(boxes, scores, 0.7, max_keep=2).tolist() == [0, 2]


def test_class_aware_nms_keeps_overlapping_boxes_of_different_classes() -> None:
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 10], [0, 1, 10, 11]], float)
    scores = np.array([0.9, 0.8, 0.7])
    cls = np.array([0, 1, 0], dtype=np.intp)
    assert batched_nms(boxes, scores, cls, 0.5).tolist() == [0, 1]
    assert nms(boxes, scores, 0.5).tolist() == [0]


def test_nms_of_nothing_and_of_empty_boxes() -> None:
    assert nms(np.zeros((0, 4)), np.zeros(0), 0.5).tolist() == []
    assert batched_nms(np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.intp), 0.5).tolist() == []
    # zero-area boxes overlap nothing (no division by zero)
    assert nms(np.array([[5, 5, 5, 5], [5, 5, 5, 5]], float), np.array([0.9, 0.8]), 0.5).tolist() == [0, 1]
    with pytest.raises(ValueError, match="2 boxes but 1 scores"):
        nms(np.zeros((2, 4)), np.zeros(1), 0.5)


box_st = st.tuples(st.floats(0, 100), st.floats(0, 100), st.floats(0.5, 40), st.floats(0.5, 40)).map(
    lambda t: (t[0], t[1], t[0] + t[2], t[1] + t[3])
)


@given(
    boxes=st.lists(box_st, min_size=0, max_size=40),
    thr=st.floats(0.05, 0.95),
    data=st.data(),
)
@settings(max_examples=200, deadline=None)
def test_nms_equals_the_textbook_greedy_algorithm(
    boxes: list[tuple[float, ...]], thr: float, data: Any
) -> None:
    scores = data.draw(st.lists(st.floats(0.0, 1.0), min_size=len(boxes), max_size=len(boxes)))
    b, s = np.array(boxes, float).reshape(-1, 4), np.array(scores, float)
    keep = nms(b, s, thr).tolist()
    assert keep == reference_nms(b, s, thr)
    for i in range(len(keep)):
        for j in range(i + 1, len(keep)):
            assert iou(b[keep[i]], b[keep[j]]) <= thr + 1e-12


@pytest.mark.parametrize("n", [MATRIX_NMS_MAX_BOXES, MATRIX_NMS_MAX_BOXES + 1, 700])
def test_both_nms_strategies_equal_the_reference(n: int) -> None:
    """Up to MATRIX_NMS_MAX_BOXES the IoU-matrix pass runs, above it the round-by-round one."""
    rng = np.random.default_rng(n)
    xy = rng.uniform(0, 300, (n, 2))
    b = np.hstack([xy, xy + rng.uniform(5, 40, (n, 2))])
    s = rng.uniform(0, 1, n).round(2)  # rounded: many equal scores, so ties are exercised too
    assert nms(b, s, 0.5).tolist() == reference_nms(b, s, 0.5)
    assert nms(b, s, 0.5, max_keep=7).tolist() == reference_nms(b, s, 0.5)[:7]


def test_to_detections_uses_pixel_index_centres_and_clips_to_the_image() -> None:
    boxes = np.array([[0.0, 0.0, 10.0, 10.0], [630.0, -5.0, 650.0, 15.0]])
    dets = to_detections(boxes, np.array([0.9, 0.5]), np.array([0, 3], np.intp), 640, 480)
    # pixels 0..9 are covered: centre 4.5 in pixel-index convention
    assert (dets[0].u_px, dets[0].v_px, dets[0].size_px, dets[0].confidence) == (4.5, 4.5, 10.0, 0.9)
    # clipped to [630, 640] x [0, 15]
    assert (dets[1].u_px, dets[1].v_px, dets[1].size_px, dets[1].class_id) == (634.5, 7.0, 12.5, 3)


def test_parse_imgsz_reads_ultralytics_metadata() -> None:
    assert parse_imgsz("[640, 480]") == (640, 480)
    assert parse_imgsz("320") == (320, 320)
    assert parse_imgsz("") is None
    assert parse_imgsz("[640]") is None
    assert parse_imgsz("[0, 640]") is None


def test_parse_names_reads_ultralytics_metadata() -> None:
    assert parse_names("{0: 'hole', 1: 'distractor'}") == {0: "hole", 1: "distractor"}
    assert parse_names("['a', 'b']") == {0: "a", 1: "b"}
    assert parse_names("__import__('os')") == {}
    assert parse_names("{0: 'hole'") == {}


@pytest.mark.parametrize(
    ("image", "match"),
    [
        (None, "image is None"),
        (np.full((8, 8, 3), np.nan, np.float32), "dtype is float32"),
        (np.zeros((0, 8, 3), np.uint8), "empty"),
        (np.zeros((8, 8, 2), np.uint8), "shape"),
    ],
)
def test_bgr_u8_refuses_unusable_images(image: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        bgr_u8(image)


def test_grey_images_are_replicated_to_three_channels() -> None:
    grey = np.arange(12, dtype=np.uint8).reshape(3, 4)
    out = bgr_u8(grey)
    assert out.shape == (3, 4, 3) and (out[:, :, 0] == grey).all() and (out[:, :, 2] == grey).all()


# --- real onnxruntime sessions ---------------------------------------------------------------------


@pytest.mark.parametrize("layout", ["channels_first", "channels_last"])
def test_fixed_output_model_end_to_end(tmp_path: Path, onnx_pkg: Any, layout: str) -> None:
    # Given: a 320x320 model that always answers these anchors (input pixels)
    rows = [
        (160.0, 160.0, 32.0, 32.0, 0.91),  # the target
        (162.0, 161.0, 32.0, 32.0, 0.80),  # a duplicate: IoU 0.84 > 0.7, suppressed
        (40.0, 100.0, 16.0, 8.0, 0.50),  # a second hit
        (300.0, 20.0, 10.0, 10.0, 0.20),  # below the confidence threshold
    ]
    names = {"names": "{0: 'hole'}", "stride": "32", "task": "detect"}
    path = fixed_output_model(tmp_path / "m.onnx", yolo_tensor(rows, 1, layout), metadata=names)
    det = detector(path)
    assert det.info.output_layout == layout
    assert det.info.input_hw_px == (320, 320) and det.info.names == {0: "hole"}
    assert det.info.provider == "CPUExecutionProvider"
    # When: a 1440x1080 frame (scale 2/9, 40 px bars top and bottom)
    hits = det.find(np.zeros((1080, 1440, 3), np.uint8))
    # Then: x_src = x_in * 4.5, y_src = (y_in - 40) * 4.5, centres in pixel-index convention
    assert len(hits) == 2
    assert (hits[0].u_px, hits[0].v_px, hits[0].size_px) == pytest.approx((719.5, 539.5, 144.0))
    assert hits[0].confidence == pytest.approx(0.91, rel=1e-6)
    assert (hits[1].u_px, hits[1].v_px, hits[1].size_px) == pytest.approx((179.5, 269.5, 54.0))


@pytest.mark.parametrize(
    ("transposed", "src_hw"),
    [(False, (1080, 1440)), (True, (480, 640)), (False, (720, 1280)), (True, (500, 300))],
)
def test_input_dependent_model_finds_the_bright_spot(
    tmp_path: Path, onnx_pkg: Any, transposed: bool, src_hw: tuple[int, int]
) -> None:
    # Given: a model that boxes the brightest input pixel, plus a fixed anchor below the threshold
    path = brightest_pixel_model(
        tmp_path / "m.onnx", 12.0, [(5.0, 5.0, 4.0, 4.0, 0.1)], transposed=transposed
    )
    det = detector(path)
    h, w = src_hw
    u0, v0 = 0.61 * w + 0.3, 0.37 * h + 0.6
    frame = bright_spot(src_hw, u0, v0, 3.0 / det.geometry(src_hw).scale_x)
    # When
    hits = det.find(frame)
    # Then: exactly the network's box, mapped through this frame's letterbox
    box = det.geometry(src_hw)
    lb = letterbox_image(frame, box)
    row, col = np.unravel_index(int(np.argmax(lb.astype(np.int32).sum(axis=2))), lb.shape[:2])
    centre = box.to_source([col + 0.5 - 6.0, row + 0.5 - 6.0, col + 0.5 + 6.0, row + 0.5 + 6.0])[0]
    assert len(hits) == 1
    assert hits[0].u_px == pytest.approx((centre[0] + centre[2]) / 2 - 0.5, abs=1e-6)
    assert hits[0].v_px == pytest.approx((centre[1] + centre[3]) / 2 - 0.5, abs=1e-6)
    assert hits[0].confidence == pytest.approx(0.9)
    # and that is on the spot drawn, within one network pixel
    assert math.hypot(hits[0].u_px - u0, hits[0].v_px - v0) <= 1.5 / box.scale_x


def test_dynamic_model_takes_the_configured_size_and_rect_padding(tmp_path: Path, onnx_pkg: Any) -> None:
    path = brightest_pixel_model(tmp_path / "m.onnx", 12.0, [], input_hw=("height", "width"))
    with pytest.raises(ModelError, match=r"dynamic .* no 'imgsz' metadata; set onnx\.input_size_px"):
        detector(path)
    exported = brightest_pixel_model(
        tmp_path / "e.onnx", 12.0, [], input_hw=("height", "width"), metadata=HOLE | {"imgsz": "[256, 320]"}
    )
    assert detector(exported).info.input_hw_px == (256, 320)
    square = detector(path, input_size_px=(320, 320))
    rect = detector(path, input_size_px=(320, 320), rect=True)
    assert square.info.input_dynamic and square.geometry((1080, 1440)).input_h_px == 320
    assert rect.geometry((1080, 1440)).input_h_px == 256
    frame = bright_spot((1080, 1440), 900.3, 300.6, 13.5)
    for det in (square, rect):
        (hit,) = det.find(frame)
        assert math.hypot(hit.u_px - 900.3, hit.v_px - 300.6) <= 1.5 * 4.5


def test_fp16_model(tmp_path: Path, onnx_pkg: Any) -> None:
    rows = [(160.0, 160.0, 32.0, 32.0, 0.75)]
    path = fixed_output_model(
        tmp_path / "m.onnx", yolo_tensor(rows, 1).astype(np.float16), metadata=HOLE, input_type="float16"
    )
    (hit,) = detector(path).find(np.zeros((320, 320, 3), np.uint8))
    assert (hit.u_px, hit.v_px, hit.size_px) == pytest.approx((159.5, 159.5, 32.0))
    assert hit.confidence == pytest.approx(0.75, abs=1e-3)


def test_class_filter_nms_mode_and_caps_on_a_model(tmp_path: Path, onnx_pkg: Any) -> None:
    rows = [
        (100.0, 100.0, 40.0, 40.0, 0.9, 0.0, 0.0),
        (102.0, 100.0, 40.0, 40.0, 0.0, 0.8, 0.0),  # overlaps anchor 0, other class
        (250.0, 250.0, 20.0, 20.0, 0.0, 0.0, 0.7),
    ]
    meta = {"names": "{0: 'hole', 1: 'screw', 2: 'marker'}"}
    path = fixed_output_model(tmp_path / "m.onnx", yolo_tensor(rows, 3), metadata=meta)
    frame = np.zeros((320, 320, 3), np.uint8)
    assert [d.class_id for d in detector(path).find(frame)] == [0, 1, 2]
    assert [d.class_id for d in detector(path, class_agnostic_nms=True).find(frame)] == [0, 2]
    assert [d.class_id for d in detector(path, target_class_ids=(0, 2)).find(frame)] == [0, 2]
    assert [d.class_id for d in detector(path, max_detections=1).find(frame)] == [0]
    assert [d.class_id for d in detector(path, conf_threshold=0.85).find(frame)] == [0]


def test_classes_are_inferred_from_the_output_when_metadata_is_missing(tmp_path: Path, onnx_pkg: Any) -> None:
    path = fixed_output_model(tmp_path / "m.onnx", np.zeros((1, 6, 2100), np.float32))
    info = detector(path).info
    assert info.num_classes == 2 and info.names == {0: "0", 1: "1"} and info.output_layout == "channels_first"
    path_t = fixed_output_model(tmp_path / "t.onnx", np.zeros((1, 2100, 6), np.float32))
    assert detector(path_t).info.output_layout == "channels_last"


# --- construction errors ---------------------------------------------------------------------------


def test_missing_and_corrupt_model_files(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match=r"model file not found: .*nope\.onnx"):
        detector(tmp_path / "nope.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07not a protobuf at all" * 10)
    with pytest.raises(ModelError, match=r"bad\.onnx: onnxruntime cannot load the model"):
        detector(bad)
    assert issubclass(ModelError, ConfigError)


@pytest.mark.parametrize(
    ("output_shape", "metadata", "match"),
    [
        (
            (1, 7, 2100),
            {"names": "{0: 'hole'}"},
            r"output shape \(1, 7, 2100\) matches neither 1 x 5 x N nor 1 x N x 5",
        ),
        ((1, 300, 6), {"names": "{0: 'hole'}"}, r"\(1, 300, 6\) matches neither"),
        ((1, 5, 2100), {"task": "segment"}, "task is 'segment'.*expected 'detect'"),
        ((1, 4, 2100), {}, r"output shape \(1, 4, 2100\), expected 1 x \(4 \+ classes\) x N"),
    ],
)
def test_wrong_output_contracts_are_refused(
    tmp_path: Path, onnx_pkg: Any, output_shape: tuple[int, ...], metadata: dict[str, str], match: str
) -> None:
    path = fixed_output_model(tmp_path / "m.onnx", np.zeros(output_shape, np.float32), metadata=metadata)
    with pytest.raises(ModelError, match=match):
        detector(path)


def test_wrong_input_contracts_are_refused(tmp_path: Path, onnx_pkg: Any) -> None:
    out = np.zeros((1, 5, 10), np.float32)
    cases = [
        ({"input_shape": [1, 1, 320, 320]}, r"shape \[1, 1, 320, 320\], expected 1 x 3 x H x W"),
        ({"input_shape": [1, 3, 320]}, "expected 1 x 3 x H x W"),
        ({"input_type": "uint8"}, r"tensor\(uint8\), expected tensor\(float\)"),
        ({"input_shape": [1, 3, 300, 320]}, "not a multiple of the model stride 32"),
    ]
    for i, (kw, match) in enumerate(cases):
        path = fixed_output_model(tmp_path / f"m{i}.onnx", out, **kw)
        with pytest.raises(ModelError, match=match):
            detector(path)


def test_two_output_models_are_refused(tmp_path: Path, onnx_pkg: Any) -> None:
    from onnx import TensorProto, helper, numpy_helper

    x = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 320, 320])
    outs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 37, 10]) for n in ("output0", "output1")]
    nodes = [
        helper.make_node(
            "Constant", [], [n], value=numpy_helper.from_array(np.zeros((1, 37, 10), np.float32))
        )
        for n in ("output0", "output1")
    ]
    path = save_model(tmp_path / "seg.onnx", nodes, [x], outs)
    with pytest.raises(ModelError, match=r"expected 1 output .* found .*output1"):
        detector(path)


def test_config_against_the_model(tmp_path: Path, onnx_pkg: Any) -> None:
    path = fixed_output_model(
        tmp_path / "m.onnx", np.zeros((1, 5, 10), np.float32), metadata={"names": "{0: 'hole'}"}
    )
    with pytest.raises(
        ModelError, match=r"input_size_px \(640, 640\) differs from the model's static input 320x320"
    ):
        detector(path, input_size_px=(640, 640))
    with pytest.raises(ModelError, match=r"target_class_ids \[0, 1\]: class 1 >= 1 classes"):
        detector(path, target_class_ids=(0, 1))
    with pytest.raises(ModelError, match="num_classes = 2 but the model's names metadata lists 1"):
        detector(path, num_classes=2)


def test_execution_providers_are_filtered_and_checked(tmp_path: Path, onnx_pkg: Any) -> None:
    import onnxruntime as ort

    path = fixed_output_model(tmp_path / "m.onnx", np.zeros((1, 5, 10), np.float32))
    with pytest.raises(ModelError, match="unknown execution provider 'CUDAExecutionProvder'"):
        detector(path, providers=("CUDAExecutionProvder", "CPUExecutionProvider"))
    missing = [
        p
        for p in ("TensorrtExecutionProvider", "CUDAExecutionProvider")
        if p not in ort.get_available_providers()
    ]
    if missing:  # on a machine with a GPU build of onnxruntime this case cannot be built
        with pytest.raises(ModelError, match=r"none of .* is available"):
            detector(path, providers=tuple(missing))
    det = detector(
        path, providers=("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
    )
    assert det.info.provider == det.info.providers[0]
    assert det.info.provider in ort.get_available_providers()


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ({"input_size_px": [320, 0]}, "set both sides or neither"),
        ({"input_size_px": [320, 300], "stride_px": 32}, "multiples of stride_px 32"),
        ({"target_class_ids": [0, 0]}, "lists a class twice"),
        ({"graph_optimization_level": "max"}, "is not one of"),
        ({"conf_threshold": 1.5}, r"is outside \[0, 1\]"),
        ({"intra_op_num_threads": -1}, "is outside"),
    ],
)
def test_profile_values_are_validated(override: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load(YoloConfig, override, source="profiles/x.yaml", path="detector.onnx")


def test_defaults_keep_onnxruntime_to_one_thread_and_cap_candidates() -> None:
    c = YoloConfig()
    assert (c.intra_op_num_threads, c.inter_op_num_threads, c.allow_spinning) == (1, 1, False)
    assert c.max_candidates == 100
    assert c.providers[-1] == "CPUExecutionProvider"
    assert c.resolved_model_path().parts[-3:] == ("flightd", "models", "hole_yolo.onnx")


def test_letterbox_type_is_frozen() -> None:
    box = letterbox_geometry((10, 10), (32, 32))
    assert isinstance(box, Letterbox)
    with pytest.raises(AttributeError):
        box.pad_left_px = 3  # type: ignore[misc]
