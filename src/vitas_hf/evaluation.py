"""
Evaluation of a stereo model over a dataset split with Accelerate: [`evaluate_stereo`] runs the model the way the
pipeline does (padding by the image processor, cropping back by its `post_process_disparity`) and adds every image to
[`~vitas_hf.metrics.StereoMetrics`], sharded across processes; [`seconds_per_pair`] summarises its timing.
"""

from __future__ import annotations

import math
import statistics
import time
from typing import Any

import torch
from accelerate import Accelerator

from .image_processing_vitastereo import ViTAStereoImageProcessor
from .metrics import StereoMetrics


@torch.inference_mode()
def evaluate_stereo(
    model: torch.nn.Module,
    dataloader: torch.utils.data.DataLoader,
    accelerator: Accelerator,
    metrics: StereoMetrics,
    num_iterations: int | None = None,
    image_processor: ViTAStereoImageProcessor | None = None,
) -> list[dict[str, Any]]:
    """
    Runs `model` (in eval mode) over a prepared dataloader of collated batches and adds every image to `metrics`.

    Inputs are padded by `image_processor.pad` (by default the processor the pipeline builds for the model) and
    predictions cropped back by its `post_process_disparity`, as the pipeline does. The statistics are gathered
    from all processes (duplicates of Accelerate's even batches dropped), so `metrics.compute()` gives the same
    result on every process.

    Returns:
        One dict per image, on every process: `dataset`, `frame_id`, `seconds` (model time for the pair),
        `no_ground_truth` and its metrics; an image without a valid ground-truth pixel (below `metrics.max_disparity`)
        has `no_ground_truth=True`, no metrics, and is left out of `metrics`; a bad sample (skipped by the transform)
        appears with its `error` instead.
    """
    model = accelerator.unwrap_model(model)  # no DDP collectives: a process may have fewer usable images
    image_processor = image_processor or ViTAStereoImageProcessor.for_model(model.config)
    was_training = model.training
    model.eval()
    rows = []
    for batch in dataloader:
        local = [{"dataset": None, "frame_id": None, "error": error} for error in batch["bad_samples"]]
        if batch["left"] is not None:
            if accelerator.device.type == "cuda":
                torch.cuda.synchronize(accelerator.device)
            start = time.perf_counter()
            inputs = image_processor.pad(batch["left"], batch["right"])
            output = model(**inputs, num_iterations=num_iterations)
            crops = image_processor.post_process_disparity(output, resized_sizes=inputs["resized_sizes"])
            prediction = torch.stack([crop["predicted_disparity"] for crop in crops])
            if accelerator.device.type == "cuda":
                torch.cuda.synchronize(accelerator.device)
            seconds = (time.perf_counter() - start) / len(prediction)
            image_statistics = metrics.image_statistics(
                prediction, batch["disparity"], batch["valid"], batch["noc_valid"]
            ).cpu()
            for index, frame_id in enumerate(batch["frame_id"]):
                local.append(
                    {
                        "dataset": batch["dataset"][index],
                        "frame_id": frame_id,
                        "seconds": seconds,
                        "statistics": image_statistics[index].tolist(),
                        "error": None,
                    }
                )
        rows += accelerator.gather_for_metrics(local, use_gather_object=True)
    model.train(was_training)
    for row in rows:
        if row["error"] is None:
            statistics_tensor = torch.tensor(row.pop("statistics"), dtype=torch.float64)
            row["no_ground_truth"] = bool(statistics_tensor[0, 0] == 0)  # no valid pixel: nothing to measure
            if not row["no_ground_truth"]:
                metrics.add_statistics(statistics_tensor[None])
                row.update(metrics.metrics_from_statistics(statistics_tensor))
    return rows


def seconds_per_pair(rows: list[dict[str, Any]]) -> float:
    """The median model time per pair of [`evaluate_stereo`]'s rows (the median leaves out the warm-up of the first)."""
    times = [row["seconds"] for row in rows if row.get("error") is None]
    return statistics.median(times) if times else math.nan


__all__ = ["evaluate_stereo", "seconds_per_pair"]
