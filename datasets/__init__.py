"""Synthetic rigs (seed twins) and the bundled default dataset."""
