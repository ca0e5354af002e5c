"""The ViTaPEs model bundle format ("vitapes-bundle/1"): the manifest's schema, verification and
precision gates (bundle), image decoding and preprocessing (preprocess), the tactile sensors'
no-contact frames (sensors), reading the outputs (outputs) and the format's errors (errors).

Training and export (model_export), the benchmarks (bench) and the service all read a bundle
through this package; it imports neither the service nor torch.
"""
