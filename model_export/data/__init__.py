"""Data loaders. Every image goes through vitapes_bundle.preprocess, the code the service runs."""
