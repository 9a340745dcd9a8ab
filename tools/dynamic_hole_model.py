"""Make the packaged hole detector's input size dynamic (same weights, same full-frame output).

    .venv/bin/python tools/dynamic_hole_model.py [MODEL.onnx]      # rewrites it in place (default: packaged)

The export of tools/train_hole_detector.py traces the decoder's cell grid as a constant of the
export size (1 x 2 x 180 x 240 for 720 x 960), which fixes the input size. Here the grid is sliced
to the input's own head size instead (the grid holds each cell's column and row, so its top-left
part is the grid of any smaller input), and the input's height and width become free dimensions.
The full-frame input (720 x 960, the `imgsz` metadata) gives the same output as before; smaller
inputs (a window round the target, flightd.perception.window) now run too, up to the export size.
The rewrite is idempotent: a model that is already dynamic is left as it is.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

GRID_NAME = "grid"


def make_dynamic(model: Any) -> bool:
    """Rewrite `model` (onnx.ModelProto) in place; False when there was nothing to change."""
    import onnx
    from onnx import helper, numpy_helper

    g = model.graph
    grid = next((i for i in g.initializer if i.name == GRID_NAME), None)
    users = [n for n in g.node if GRID_NAME in n.input]
    if grid is None or not users:
        return False
    if len(users) != 1 or users[0].op_type != "Add":
        raise ValueError(f"expected one Add reading {GRID_NAME!r}, found {[n.op_type for n in users]}")
    add = users[0]
    other = next(x for x in add.input if x != GRID_NAME)  # the (1, 2, gh, gw) offsets tensor
    arr = numpy_helper.to_array(grid)
    if arr.ndim != 4 or arr.shape[:2] != (1, 2):
        raise ValueError(f"{GRID_NAME!r} has shape {arr.shape}, expected (1, 2, gh, gw)")

    def const(name: str, values: list[int]) -> Any:
        return helper.make_node(
            "Constant",
            [],
            [name],
            value=numpy_helper.from_array(np.asarray(values, dtype=np.int64), name),
        )

    nodes = [
        helper.make_node("Shape", [other], ["grid_dyn/shape"]),
        const("grid_dyn/hw_start", [2]),
        const("grid_dyn/hw_end", [4]),
        helper.make_node(
            "Slice", ["grid_dyn/shape", "grid_dyn/hw_start", "grid_dyn/hw_end"], ["grid_dyn/hw"]
        ),
        const("grid_dyn/zeros", [0, 0]),
        const("grid_dyn/axes", [2, 3]),
        helper.make_node(
            "Slice", [GRID_NAME, "grid_dyn/zeros", "grid_dyn/hw", "grid_dyn/axes"], ["grid_dyn/grid"]
        ),
    ]
    add.input[list(add.input).index(GRID_NAME)] = "grid_dyn/grid"
    at = list(g.node).index(add)
    for k, n in enumerate(nodes):
        g.node.insert(at + k, n)
    dims = g.input[0].type.tensor_type.shape.dim
    dims[2].ClearField("dim_value")
    dims[2].dim_param = "height"
    dims[3].ClearField("dim_value")
    dims[3].dim_param = "width"
    out_dims = g.output[0].type.tensor_type.shape.dim
    out_dims[2].ClearField("dim_value")
    out_dims[2].dim_param = "anchors"
    del g.value_info[:]
    onnx.checker.check_model(model)
    return True


def main(argv: list[str] | None = None) -> int:
    import onnx

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    default = Path(__file__).resolve().parents[1] / "flightd" / "models" / "hole_yolo.onnx"
    ap.add_argument("model", nargs="?", type=Path, default=default)
    args = ap.parse_args(argv)
    model = onnx.load(str(args.model))
    if not make_dynamic(model):
        print(f"{args.model}: already dynamic (no constant grid)")
        return 0
    onnx.save(model, str(args.model))
    print(f"{args.model}: input size now dynamic")
    return 0


if __name__ == "__main__":
    sys.exit(main())
