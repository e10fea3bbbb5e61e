"""Rendered scenes with ground truth: motions, the renderer, `hjm synth`."""
