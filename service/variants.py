"""Model precision variants. Only fp32 model.onnx is shipped; int8 is derived from it at start-up
(ONNX Runtime's transformer optimizer fuses attention/LayerNorm/GELU, then dynamic int8
quantisation of the MatMuls) and cached under data_dir, keyed by the fp32 file's sha256.
"""

from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

from service.bundle import Bundle

logger = logging.getLogger(__name__)


def derive_fused(src: Path, dst: Path, num_heads: int, hidden: int) -> dict[str, int]:
    """fp32 graph with attention, LayerNorm and GELU fused; returns the fused-operator counts."""
    from onnxruntime.transformers import optimizer

    opt = optimizer.optimize_model(str(src), model_type="vit", num_heads=num_heads, hidden_size=hidden,
                                   opt_level=1, use_gpu=False)
    opt.save_model_to_file(str(dst))
    return {k: int(v) for k, v in opt.get_fused_operator_statistics().items() if v}


def derive_int8(src: Path, dst: Path, num_heads: int, hidden: int) -> None:
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    dst.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=dst.parent) as tmp:
        fused = Path(tmp) / "fused.onnx"
        stats = derive_fused(src, fused, num_heads, hidden)
        logger.info("fused operators: %s", stats)
        staged = Path(tmp) / "int8.onnx"
        quantize_dynamic(str(fused), str(staged), weight_type=QuantType.QInt8, per_channel=False,
                         extra_options={"DefaultTensorType": onnx.TensorProto.FLOAT})
        os.replace(staged, dst)


def model_file_for(bundle: Bundle, variant: str, data_dir: Path) -> Path:
    """The ONNX file to load for `variant`, deriving and caching it when needed."""
    if variant == "fp32":
        return bundle.model_path
    if variant != "int8":
        raise ValueError(f"unknown variant {variant!r}; use fp32 or int8")
    digest = bundle.manifest.files["model.onnx"].sha256[:16]
    dst = data_dir / "variants" / f"{bundle.name}-{digest}-int8.onnx"
    if not dst.exists():
        arch = bundle.manifest.architecture
        logger.info("deriving the int8 variant of %s into %s", bundle.name, dst)
        derive_int8(bundle.model_path, dst, arch.num_heads, arch.embed_dim)
    return dst
