"""The filters: the HJM filter, the naive filter, what they share, resamplers (pure JAX)."""
