"""
One preprocessing path: a pair read by the dataset reader (and evaluated) and the same pair given to the pipeline
reach the model as identical tensors, and evaluation crops exactly the region the image processor padded.
"""

from __future__ import annotations

import torch

from tests.helpers.dataset_writers import write_kitti
from vitas_hf import StereoMatchingPipeline
from vitas_hf.data.layouts import load_stereo_records
from vitas_hf.data.transforms import StereoTransform, collate_stereo_batch
from vitas_hf.evaluation import evaluate_stereo
from vitas_hf.metrics import StereoMetrics

SIZE = (40, 90)  # padded to 64 x 128 by the processor


def test_dataset_evaluation_and_pipeline_feed_and_crop_the_model_alike(tmp_path, model, accelerator, monkeypatch):
    write_kitti(tmp_path, num_frames=1, height=SIZE[0], width=SIZE[1])
    records = load_stereo_records("kitti2015", tmp_path, split="all")
    loader = torch.utils.data.DataLoader(
        records.with_transform(StereoTransform()), batch_size=1, collate_fn=collate_stereo_batch
    )
    calls, outputs, scored = [], [], []
    metrics = StereoMetrics(max_disparity=model.config.max_disparity)
    image_statistics = metrics.image_statistics
    monkeypatch.setattr(
        metrics,
        "image_statistics",
        lambda prediction, *args: scored.append(prediction) or image_statistics(prediction, *args),
    )
    hooks = [
        model.register_forward_pre_hook(lambda module, args, kwargs: calls.append(kwargs), with_kwargs=True),
        model.register_forward_hook(lambda module, args, output: outputs.append(output.predicted_disparity)),
    ]
    try:
        model.to_fastest_layout(torch.float32)  # the pipeline's weight layout, which float32 rounds by on some CPUs
        evaluate_stereo(model, loader, accelerator, metrics)
        # in float32 as evaluation computes, where "auto" would pick bfloat16 on a CPU with native bfloat16
        stereo = StereoMatchingPipeline(model=model, device="cpu", dtype="float32")
        result = stereo((records[0]["left_path"], records[0]["right_path"]))
    finally:
        for hook in hooks:
            hook.remove()

    evaluation, pipeline = calls
    for key in ("pixel_values_left", "pixel_values_right", "resized_sizes"):
        assert torch.equal(evaluation[key], pipeline[key]), key
    assert evaluation["pixel_values_left"].shape == (1, 3, 64, 128)
    assert evaluation["resized_sizes"].tolist() == [list(SIZE)]
    assert evaluation["num_iterations"] is None and pipeline["num_iterations"] is None

    (prediction,) = scored
    assert prediction.shape == (1, *SIZE)
    assert torch.equal(prediction, outputs[0][:, : SIZE[0], : SIZE[1]])
    assert torch.equal(prediction[0], result["predicted_disparity"])
