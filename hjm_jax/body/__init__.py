"""The body the arms hang on: the torso as the root of the hierarchy."""
