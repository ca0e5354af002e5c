"""The ViTaPEs model bundle format ("vitapes-bundle/1"): loading a bundle and the `Bundle` it gives
(bundle, which also re-exports the names below), the manifest's schema (manifest, on the base in
schema), the precisions and their accuracy gate (precisions), manifest.json on disk and its files'
sums (files), the manifest against the ONNX graphs (graph), the reference gallery (references),
image decoding and preprocessing (preprocess), the tactile sensors' no-contact frames (sensors),
reading the outputs (outputs) and the format's errors (errors).

Training and export (model_export), the benchmarks (bench) and the service all read a bundle
through this package; it imports neither the service nor torch.
"""
