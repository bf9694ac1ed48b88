"""The inference backends, named once (``infer.Segmenter`` and every command line take these).

A module of its own so that the command lines can list them without importing torch (the perception
service in oracle mode never loads the model).
"""

from __future__ import annotations

BACKENDS = ("auto", "torch", "onnx")  # auto: onnx on CPU when onnxruntime is installed, else torch
