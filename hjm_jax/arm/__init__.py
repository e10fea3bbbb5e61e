"""The arm model: projection, sphere constraint, dynamics, appearance, likelihood (pure JAX)."""
