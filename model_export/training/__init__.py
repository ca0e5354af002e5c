"""Training by concern: options (the typed config), inputs, augment, batches, checkpoints, distill,
provenance, and the loop that uses them (loop.train)."""
