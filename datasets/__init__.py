"""Synthetic rigs (seed twins) and the bundled default dataset."""

from pathlib import Path

#: The bundled default dataset: a simulated robotic-US cell (rig ``zphantom_tracked``, seed 0).
DEFAULT_DATASET = Path(__file__).resolve().parent / "default"


def default_dataset() -> Path:
    return DEFAULT_DATASET
