"""Offline tools: synthetic recordings (``simulate``), scoring results against ground truth
(``evaluation``), the benchmarks (``bench``) and generated stand-in ONNX models (``stand_in_models``)."""
