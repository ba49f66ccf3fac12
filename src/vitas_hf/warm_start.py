"""Video warm start: each frame's refinement starts from the previous frame's disparity, with a scene-cut guard."""

from __future__ import annotations

import os
from typing import Any

import PIL.Image
import torch

DEFAULT_SCENE_CUT = 0.25
"""[`VideoWarmStart`]'s default guard, in pixels: a warm start whose first refinement step moves the frame by more
than this (its `first_update`, [`~vitas_hf.backends.base.update_size`]) is taken for a change of scene (a cut, or
motion that moved the depths the previous answer holds) and the frame is predicted again from a cold start. A frame
that did not change starts at its answer, since the warm start carries the refinement's own working-scale state:
on the shipped model its first updates stayed below 0.1 px on a static sequence under sensor noise, and were
0.46 px and more on a camera panning 3 px per frame (docs/performance.md, "Adaptive iterations and warm
starts")."""


class VideoWarmStart:
    """
    Predicts a video's frames one after another, each warm-started from the previous frame's disparity (at the
    model's working scale, as the refinement left it, so that a frame that did not change starts at its answer).

    A warm start helps where consecutive frames see nearly the same depths (a static camera): the
    refinement starts close to its answer, so `num_iterations="auto"` stops sooner, and the answer flickers less
    because each frame starts where the last one ended. It hurts where the previous disparity no longer fits: after a
    scene cut, and where the camera or objects moved (the shipped model's refinement does not undo a start several
    pixels off); the guard catches both as a first refinement step larger than `scene_cut` pixels and predicts the
    frame again from a cold start (the frame then costs two passes).

    ```python
    >>> warm_start = VideoWarmStart()
    >>> for left, right in frames:
    ...     result = warm_start(stereo, left, right, num_iterations="auto")
    ...     result["warm_start"]  # False for the first frame and after a scene cut
    ```

    Args:
        scene_cut: the guard's threshold in pixels (`None`: no guard, every frame after the first is warm).
    """

    def __init__(self, scene_cut: float | None = DEFAULT_SCENE_CUT):
        if scene_cut is not None and not scene_cut >= 0:
            raise ValueError(f"scene_cut must be a non-negative number of pixels or None, got {scene_cut}")
        self.scene_cut = scene_cut
        self.previous: torch.Tensor | None = None
        self.previous_size: tuple[int, int] | None = None

    def reset(self) -> None:
        """Forgets the previous frame: the next one starts cold."""
        self.previous = self.previous_size = None

    def initial_disparity(self, size: tuple[int, int]) -> torch.Tensor | None:
        """The warm start for a frame of `size` (H, W): the previous frame's disparity at the model's working scale
        (the pipeline's `"working_disparity"`, from which the refinement continues where it ended), or `None` (the
        first frame, or a frame of another size)."""
        if self.previous is None or self.previous_size != tuple(size):
            return None
        return self.previous

    def is_scene_cut(self, result: dict[str, Any]) -> bool:
        """Whether a warm-started `result` (the pipeline's, with its `first_update`) moved too far in its first
        step to trust its start."""
        first_update = result.get("first_update")
        return self.scene_cut is not None and first_update is not None and first_update > self.scene_cut

    def __call__(self, stereo, left, right, **options) -> dict[str, Any]:
        """
        The stereo-matching pipeline's result for the frame pair `(left, right)`, warm-started where the guard allows;
        `options` are the pipeline's (`num_iterations="auto"` to stop early). The result also holds `"warm_start"`:
        whether the kept prediction started from the previous frame.
        """
        if options.get("lr_check"):
            raise ValueError("a warm start does not go with lr_check: it has no right-view disparity to start from")
        size = _image_size(left)
        initial = self.initial_disparity(size)
        result = stereo((left, right), initial_disparity=initial, **options)
        warm = initial is not None
        if warm and self.is_scene_cut(result):
            result, warm = stereo((left, right), **options), False
        result["warm_start"] = warm
        self.previous = result["working_disparity"]
        self.previous_size = tuple(size)
        return result


def _image_size(image) -> tuple[int, int]:
    """(H, W) of an image path, a PIL image, an (H, W, C) array or a (C, H, W) tensor, as the pipeline reads them."""
    if isinstance(image, str | os.PathLike):
        with PIL.Image.open(image) as opened:
            return opened.height, opened.width
    if isinstance(image, PIL.Image.Image):
        return image.height, image.width
    if isinstance(image, torch.Tensor):
        return tuple(image.shape[-2:])
    return tuple(image.shape[:2])


__all__ = ["DEFAULT_SCENE_CUT", "VideoWarmStart"]
