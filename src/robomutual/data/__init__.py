"""Episode stores, dataset readers and the embedding cache."""
