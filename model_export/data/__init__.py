"""Data loaders. Every image goes through service.preprocess, the code the service runs."""
