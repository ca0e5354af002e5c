"""The accuracy gate and what is measured against it: the precisions a bundle offers (manifest.json
`precisions`), each runtime's check of one, and the check of the served decoding
(`preprocess.decode_check`).

A precision other than ONNX Runtime fp32, or a decoding other than the training's, may be served only
with a passing check; `gate_failures` is the one judgement both kinds of check use.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from vitapes_bundle.schema import Schema

__all__ = [
    "FLOAT_SLACK",
    "GATE",
    "DecodeCheck",
    "Gate",
    "PrecisionCheck",
    "PrecisionEntry",
    "gate_failures",
]


class Gate(Schema):
    """The accuracy gate a precision must meet, against ONNX Runtime fp32 on the evaluation pairs,
    before `auto` may serve it. The primary head is the manifest's first (category by default)."""

    min_top1_agreement: float = 0.99
    min_cosine: float = 0.99
    max_accuracy_drop: float = 0.005


GATE = Gate()
FLOAT_SLACK = 1e-9  # what float arithmetic adds to a difference of two ratios of pair counts


class PrecisionCheck(Schema):
    """One runtime at one precision, measured against ONNX Runtime fp32 on `pairs` evaluation pairs."""

    runtime: Literal["onnxruntime", "openvino"]
    pairs: int = Field(gt=0)
    data: str
    top1_agreement: dict[str, float]  # per head: share of pairs with the same top-1 label as fp32
    min_cosine: float  # smallest cosine between this engine's embedding and fp32's
    accuracy: dict[str, float]  # per head, top-1 against the labels
    fp32_accuracy: dict[str, float]
    # The model file this runtime ran and serves, where it is not the precision's own `file`: ONNX
    # Runtime serves int8 from a dynamically quantised file (its AVX2 kernels run that form faster
    # than the QDQ file OpenVINO reads). Listed in `files` like every model file.
    file: str | None = None
    method: str | None = None  # how `file` was made
    cpu: str | None = None  # the CPU the check ran on (as lscpu names it); None: not recorded

    def failures(self, gate: Gate = GATE) -> list[str]:
        """What misses the gate (empty: passed), judged on the primary (first) head."""
        return gate_failures(self.top1_agreement, self.min_cosine, self.accuracy, self.fp32_accuracy, "fp32", gate)


class DecodeCheck(Schema):
    """The served decoding (`decode`, `resize`: JPEG frames at reduced DCT scale, a bilinear resize)
    against the training's (every pixel, INTER_AREA), both through ONNX Runtime fp32 on `pairs`
    evaluation pairs: the precisions' gate, with the training's decoding the reference."""

    pairs: int = Field(gt=0)
    data: str
    # what was measured; the defaults are what checks written before `resize` existed measured
    decode: Literal["full", "jpeg-dct-scaled"] = "jpeg-dct-scaled"
    resize: Literal["cv2.INTER_AREA", "cv2.INTER_LINEAR"] = "cv2.INTER_AREA"
    top1_agreement: dict[str, float]  # per head: share of pairs with the same top-1 label
    min_cosine: float  # smallest cosine between the two decodings' embeddings
    accuracy: dict[str, float]  # per head, top-1 against the labels, the served decoding
    full_decode_accuracy: dict[str, float]  # the same with the training's decoding

    def failures(self, gate: Gate = GATE) -> list[str]:
        return gate_failures(
            self.top1_agreement, self.min_cosine, self.accuracy, self.full_decode_accuracy, "full decoding", gate
        )


def gate_failures(
    top1_agreement: dict[str, float],
    min_cosine: float,
    accuracy: dict[str, float],
    reference_accuracy: dict[str, float],
    reference: str,
    gate: Gate = GATE,
) -> list[str]:
    """What misses `gate` (empty: passed) against `reference`, judged on the primary (first) head."""
    head = next(iter(top1_agreement))
    out = []
    if top1_agreement[head] < gate.min_top1_agreement:
        out.append(f"{head} top-1 agreement {top1_agreement[head]:.4f} < {gate.min_top1_agreement}")
    if min_cosine < gate.min_cosine:
        out.append(f"min embedding cosine {min_cosine:.4f} < {gate.min_cosine}")
    drop = reference_accuracy[head] - accuracy[head]
    # A drop of exactly the limit passes: one pair in 200 is 0.5 points, and 0.900 - 0.895 is
    # 0.0050000000000000044 in floating point.
    if drop > gate.max_accuracy_drop + FLOAT_SLACK:
        out.append(f"{head} accuracy {drop * 100:.2f} points below {reference} (> {gate.max_accuracy_drop * 100})")
    return out


class PrecisionEntry(Schema):
    """A precision the bundle offers: its model file (listed in `files`) and how it was checked."""

    file: str
    method: str
    checks: list[PrecisionCheck] = []

    def model_files(self) -> list[str]:
        """The precision's file and every runtime's own file, once each."""
        return list(dict.fromkeys([self.file, *(c.file for c in self.checks if c.file)]))
