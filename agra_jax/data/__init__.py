"""Data: dataset sources, windows, normalisation, text embeddings and the grain pipeline."""
