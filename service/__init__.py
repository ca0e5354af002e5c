"""ViTaPEs inference service: ONNX Runtime behind FastAPI with dynamic batching. Never imports torch."""
