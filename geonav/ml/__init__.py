"""The classifier: the only layer that imports torch."""
