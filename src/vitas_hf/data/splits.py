"""How a set of frames without a published split is split into training and held-out frames."""

from __future__ import annotations

from collections.abc import Sequence


def held_out_every(stems: Sequence[str], fraction: float) -> set[str]:
    """
    Every (1 / `fraction`)-th of the sorted `stems`, evenly spaced: `round(len(stems) * fraction)` of them, the same
    ones for the same stems.
    """
    if not 0 < fraction < 1:
        raise ValueError(f"val_fraction must be between 0 and 1, got {fraction}")
    ordered = sorted(stems)
    return {stem for index, stem in enumerate(ordered) if int((index + 1) * fraction) > int(index * fraction)}


__all__ = ["held_out_every"]
