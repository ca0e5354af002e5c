"""ViTaPEs model definition, synthetic data, training, evaluation and export (torch lives here)."""
