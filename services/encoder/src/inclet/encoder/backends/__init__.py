"""Model backends. They know models, never HTTP: see `base.py` for the interface."""
