"""Perception: camera models, detectors (blob, ONNX YOLO), depth fusion and the 3D lift."""
