"""The names of the inference runtimes and precisions: what VITAPES_RUNTIME and VITAPES_PRECISION
accept besides `auto`.

A leaf, importing nothing of the project: the settings validate against these names, and the engine
registry (service/engines/registry.py) registers its runtimes under them. It lies outside
service/engines/ because importing any module there runs that package's __init__, which imports the
settings back (tests/repo/test_import_cycles.py).
"""

from __future__ import annotations

from typing import Literal, get_args

__all__ = ["PRECISIONS", "RUNTIME_NAMES", "Precision"]

# In the registry's order of registration (the settings' error message lists them so).
RUNTIME_NAMES = ("onnxruntime", "openvino")

# int8 is a bundle's quantised model, bf16 an OpenVINO mode, fp16 a TensorRT mode.
Precision = Literal["fp32", "bf16", "int8", "fp16"]
PRECISIONS: tuple[str, ...] = get_args(Precision)
