"""Stage 1, what is in view: the COCO detector (its build, ONNX rewrite, letterbox, outputs) and keyframe selection."""
