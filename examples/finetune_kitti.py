#!/usr/bin/env python
r"""
Fine-tune (or pre-train) ViTAStereo with Accelerate, following the paper: AdamW (weight decay 1e-5) with a one-cycle
schedule (IGEV-Stereo's: 1% warm-up, linear decay, lr 2e-4), the backbone frozen except its last blocks, BatchNorm
frozen, 22 GRU iterations, random 320 x 720 crops with colour, rescaling and erasing augmentation.

    accelerate launch examples/finetune_kitti.py \
        --model_name_or_path converted/vitastereo --dataset kitti --data_root /data/KITTI --output_dir runs/kitti

See docs/training.md for the data layouts, the flags and multi-GPU / multi-node launches.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import logging
import math
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import datasets
import torch
from accelerate import Accelerator
from accelerate.logging import get_logger
from accelerate.tracking import get_available_trackers
from accelerate.utils import LoggerType, send_to_device, set_seed
from tqdm.auto import tqdm

from vitas_hf import ViTAStereoConfig, ViTAStereoModel
from vitas_hf.cli import UsageError, check_model_source, refused_input, run_script
from vitas_hf.commands.arguments import (
    ArgumentParser,
    add_dataset_reader_arguments,
    dataset_reader_options,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
)
from vitas_hf.data.augmentation import ColorJitter, StereoAugmentation
from vitas_hf.data.datasets import (
    DATASET_READERS,
    StereoSampleError,
    StereoTransform,
    collate_stereo_batch,
    decode_record,
    load_stereo_records,
    mix_datasets,
    split_mismatched_files,
    split_missing_files,
    with_stereo_transform,
)
from vitas_hf.data.hf_datasets import StreamingStereoDataset, stream_stereo_rows
from vitas_hf.evaluation import evaluate_stereo, seconds_per_pair
from vitas_hf.ground_truth import CropWarnings, records_with_ground_truth
from vitas_hf.metrics import StereoMetrics
from vitas_hf.training import (
    CHECKPOINT_PATTERN,
    NAN_POLICIES,
    TRAINING_STATE_NAME,
    EpochSampler,
    GuardedOptimizationStep,
    LauncherWatch,
    TrainingState,
    any_process,
    checkpoint_dirs,
    epoch_batches,
    parameter_groups,
    prune_checkpoints,
    resolve_checkpoint,
    save_checkpoint,
    save_pretrained_atomically,
)

logger = get_logger(__name__)
TRAIN_LOG_NAME = "train_log.jsonl"
TRAINING_ARGS_NAME = "training_args.json"
TRACKER_PROJECT = "vitastereo"  # the trackers' run folder in --output_dir
RUN_LOGS = (TRAIN_LOG_NAME, TRAINING_ARGS_NAME, TRACKER_PROJECT)
NO_ROBUST_SCALE = "none"  # --loss_robust_scale none: the released L1, whatever the model's config says
LOSS_FLAGS = ("loss_edge_weight", "loss_thin_weight", "loss_robust_scale")
CONFIG_FLAGS = (*LOSS_FLAGS, "igev_refinement_start_noise", "igev_lookup_volume_dropout")
"""The flags that set fields of the model's config (the training objective), over the model's own."""
RUN_MODELS = ("best", "final")
RESUME_MAY_CHANGE = frozenset(
    {
        "output_dir",
        "overwrite_output_dir",
        "resume_from_checkpoint",
        "max_train_minutes",
        "checkpointing_steps",
        "checkpoints_total_limit",
        "eval_steps",
        "report_to",
        "dataloader_num_workers",
    }
)
"""The flags a resumed run may change: where and how often it saves, evaluates and logs, and its time budget. Every
other flag decides what the weights become, or what `best/` is chosen on, and must be the first run's."""


def probability_below_one(text: str) -> float:
    """An argument that must be a number in [0, 1)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a probability in [0, 1), got {text!r}") from None
    if not 0 <= value < 1:
        raise argparse.ArgumentTypeError(f"must be a probability in [0, 1), got {text!r}")
    return value


def tracker_name(text: str) -> str:
    """--report_to's value: one of Accelerate's trackers that is installed, `all` or `none`."""
    names = ["none", *(tracker.value for tracker in LoggerType)]
    if text not in names:
        raise argparse.ArgumentTypeError(f"must be one of {', '.join(names)}, got {text!r}")
    if text not in ("none", "all") and text not in get_available_trackers():
        raise argparse.ArgumentTypeError(f"{text} is not installed here (pip install {text}), or give none")
    return text


def prefix_and_scale(text: str) -> tuple[str, float]:
    """--learning_rate_scale's PREFIX=S: a parameter-name prefix and a positive factor."""
    prefix, _, scale = text.rpartition("=")
    with contextlib.suppress(ValueError, argparse.ArgumentTypeError):  # not a number, or not above 0
        if prefix:
            return prefix, positive_float(scale)
    raise argparse.ArgumentTypeError(f"must be PREFIX=SCALE with SCALE > 0 (e.g. backend.cnet.=0.02), got {text!r}")


def robust_scale_argument(text: str) -> float | str:
    """--loss_robust_scale's value: a positive number of px, or 'none' for the released L1 (over the config's)."""
    if text.lower() == NO_ROBUST_SCALE:
        return NO_ROBUST_SCALE
    with contextlib.suppress(ValueError, argparse.ArgumentTypeError):
        return positive_float(text)
    raise argparse.ArgumentTypeError(f"must be a positive number of px or '{NO_ROBUST_SCALE}', got {text!r}")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    model = parser.add_argument_group("model")
    model.add_argument("--model_name_or_path", help="a folder saved with save_pretrained (e.g. a converted model)")
    model.add_argument("--config_name", help="a config.json (or its folder) for a randomly initialised model")
    model.add_argument(
        "--num_iterations",
        type=positive_int,
        help="GRU iterations in training (default: the model's train_iterations, 22 released)",
    )
    model.add_argument(
        "--eval_iterations",
        type=positive_int,
        help="GRU iterations at evaluation (default: the model's eval_iterations, 32 released)",
    )
    model.add_argument("--train_batch_norm", action="store_true", help="update BatchNorm (frozen by default)")
    model.add_argument(
        "--train_refinement_only",
        action="store_true",
        help="train only the back end's recurrent refinement (IGEV: context network, GRUs, their upsampling); the "
        "backbone, the adapter and the initial estimate stay fixed",
    )
    model.add_argument(
        "--num_trainable_backbone_layers",
        type=int,
        help="backbone blocks left trainable (default: config.num_trainable_backbone_layers; -1: all)",
    )
    for region, what in (("edge", "within 2 px of a depth edge"), ("thin", "of thin near structures (up to 5 px)")):
        model.add_argument(
            f"--loss_{region}_weight",
            type=positive_float,
            metavar="W",
            help=f"loss weight of the ground-truth pixels {what}, against 1 (default: the config's, 1.0 as released)",
        )
    model.add_argument(
        "--loss_robust_scale",
        type=robust_scale_argument,
        metavar="S",
        help="count each pixel's loss term l as S * log(1 + l / S), S in px, so that gross errors pull less than near "
        "misses; 'none': the released L1 (default: the config's, none as released)",
    )
    model.add_argument(
        "--igev_refinement_start_noise",
        type=non_negative_float,
        metavar="PX",
        help="IGEV: start the refinement of half the training pairs from the initial estimate plus a smooth random "
        "offset of this standard deviation (full-resolution px), so that the updates learn to correct large errors "
        "(default: the config's, 0 as released; 0 switches off a model's own)",
    )
    model.add_argument(
        "--igev_lookup_volume_dropout",
        type=probability_below_one,
        metavar="P",
        help="IGEV: with probability P per training pair and step, the GRUs' lookup gives the all-pairs correlation "
        "alone (the geometry volume's channels zeroed), so that the updates learn to read it (default: the config's, "
        "0: never, as released)",
    )
    model.add_argument(
        "--channels_last", action="store_true", help="channels-last memory format (faster convolutions on CPU)"
    )

    data = parser.add_argument_group("data")
    data.add_argument(
        "--dataset",
        nargs="+",
        required=True,
        choices=sorted(DATASET_READERS),
        metavar="NAME",
        help=f"training dataset(s), mixed when several: {', '.join(sorted(DATASET_READERS))}",
    )
    data.add_argument(
        "--data_root",
        nargs="+",
        help="one root folder per --dataset (optional for 'synthetic' alone: scenes are rendered, not read)",
    )
    data.add_argument(
        "--dataset_weights",
        nargs="+",
        type=float,
        help="mixing weights, one per --dataset (default: concatenate at natural sizes)",
    )
    data.add_argument("--train_split", default="train", choices=("train", "all"))
    data.add_argument(
        "--eval_dataset",
        choices=sorted(DATASET_READERS),
        help="evaluation dataset (default: the first --dataset, if it has an eval split)",
    )
    data.add_argument("--eval_data_root", help="its root (default: the first --data_root)")
    data.add_argument("--max_eval_samples", type=positive_int, help="evaluate on the first N pairs only")
    add_dataset_reader_arguments(data)
    data.add_argument(
        "--crop_size",
        nargs=2,
        type=positive_int,
        default=(320, 720),
        metavar=("HEIGHT", "WIDTH"),
        help="random crop (padded to the model's padding_multiple for the forward pass)",
    )
    data.add_argument("--no_augmentation", action="store_true", help="random crops only (no colour, scale, erasing)")
    data.add_argument(
        "--skip_bad_samples",
        action="store_true",
        help="skip and count missing or corrupt samples instead of stopping with an error",
    )
    data.add_argument("--dataloader_num_workers", type=non_negative_int, default=0)
    data.add_argument(
        "--streaming",
        action="store_true",
        help="--dataset hf: stream the training rows (a save_to_disk or parquet folder, or a Hub id) instead of "
        "loading them; needs --max_steps",
    )
    data.add_argument(
        "--shuffle_buffer", type=positive_int, default=1000, help="--streaming: rows in the shuffle buffer"
    )

    optimization = parser.add_argument_group("optimisation")
    optimization.add_argument(
        "--max_steps", type=positive_int, help="optimisation steps (default: from --num_train_epochs)"
    )
    optimization.add_argument(
        "--num_train_epochs", type=positive_float, default=200, help="paper: 200 for KITTI fine-tuning"
    )
    optimization.add_argument(
        "--max_train_minutes",
        type=positive_float,
        help="wall-clock budget of this process's training: at the first step past it, stop as at the last step "
        "(evaluate, checkpoint, save final/); the schedule stays that of --max_steps",
    )
    optimization.add_argument("--per_device_train_batch_size", type=positive_int, default=2)
    optimization.add_argument("--gradient_accumulation_steps", type=positive_int, default=1)
    optimization.add_argument(
        "--learning_rate", type=positive_float, default=2e-4, help="peak of the one-cycle schedule"
    )
    optimization.add_argument(
        "--learning_rate_scale",
        nargs="+",
        type=prefix_and_scale,
        default=[],
        metavar="PREFIX=S",
        help="parameters whose name starts with PREFIX learn at S x --learning_rate (the first matching PREFIX "
        "counts), e.g. backend.cnet.=0.02; a resume needs the run's own scales",
    )
    optimization.add_argument("--weight_decay", type=non_negative_float, default=1e-5)
    optimization.add_argument("--adam_epsilon", type=positive_float, default=1e-8)
    optimization.add_argument(
        "--warmup_fraction", type=probability_below_one, default=0.01, help="OneCycleLR pct_start, in [0, 1)"
    )
    optimization.add_argument("--max_grad_norm", type=float, default=1.0, help="<= 0: no clipping")
    optimization.add_argument(
        "--nan_policy",
        default="skip",
        choices=NAN_POLICIES,
        help="on a NaN / inf loss: skip the step (loudly) or stop",
    )
    optimization.add_argument(
        "--mixed_precision", choices=("no", "fp16", "bf16"), help="default: accelerate launch's setting"
    )
    optimization.add_argument("--seed", type=int, default=0)

    run = parser.add_argument_group("run")
    run.add_argument("--output_dir", required=True)
    run.add_argument("--overwrite_output_dir", action="store_true", help="allow starting afresh over an earlier run")
    run.add_argument("--checkpointing_steps", type=non_negative_int, default=500, help="0: at the last step only")
    run.add_argument("--checkpoints_total_limit", type=positive_int, help="keep only the N latest checkpoints")
    run.add_argument("--resume_from_checkpoint", help="'latest' (in --output_dir; starts afresh if none) or a path")
    run.add_argument(
        "--eval_steps",
        type=non_negative_int,
        default=500,
        help="evaluate (and keep the best model) every N steps (0: never)",
    )
    run.add_argument(
        "--eval_max_disparity", type=positive_float, help="ground truth limit of the metrics (default: config)"
    )
    default_tracker = "tensorboard" if importlib.util.find_spec("tensorboard") else "none"
    run.add_argument(
        "--report_to",
        type=tracker_name,
        default=default_tracker,
        help=f"an Accelerate tracker, 'all' or 'none' (default {default_tracker})",
    )
    args = parser.parse_args(argv)

    if (args.model_name_or_path is None) == (args.config_name is None):
        parser.error("give exactly one of --model_name_or_path and --config_name")
    if args.model_name_or_path is not None:
        check_model_source(args.model_name_or_path, "--model_name_or_path")
    if args.data_root is None:
        if set(args.dataset) != {"synthetic"}:
            parser.error("--data_root is required for datasets other than 'synthetic'")
        args.data_root = [None] * len(args.dataset)
    if len(args.data_root) != len(args.dataset):
        parser.error(f"--data_root needs one folder per --dataset ({len(args.dataset)}), got {len(args.data_root)}")
    if args.dataset_weights is not None and len(args.dataset_weights) != len(args.dataset):
        parser.error("--dataset_weights needs one weight per --dataset")
    if args.streaming and (args.dataset != ["hf"] or args.max_steps is None or args.dataloader_num_workers):
        parser.error("--streaming streams one --dataset hf and needs --max_steps (and --dataloader_num_workers 0)")
    return args


def without_bad_samples(records: datasets.Dataset, use: str, args: argparse.Namespace) -> tuple[datasets.Dataset, int]:
    """
    `records` without the samples whose files are missing, unreadable or of different sizes, and how many those were;
    they stop the run here, named, unless --skip_bad_samples (then they are dropped and counted).
    """
    records, missing = split_missing_files(records)
    records, mismatched = split_mismatched_files(records)
    bad = missing + mismatched
    if bad and not args.skip_bad_samples:
        listed = "; ".join(bad[:10]) + (f"; ... and {len(bad) - 10} more" if len(bad) > 10 else "")
        raise UsageError(f"{len(bad)} bad {use} sample(s): {listed} (--skip_bad_samples skips them)")
    if bad:
        logger.warning(f"skipping {len(bad)} bad {use} sample(s), e.g. {bad[0]}")
    return records, len(bad)


def load_records(
    names: list[str], roots: list[str], split: str, args: argparse.Namespace
) -> tuple[datasets.Dataset, int]:
    """The records of each dataset's split, mixed, without bad samples (see `without_bad_samples`), and their count."""
    with refused_input():  # an unknown dataset, a missing folder, no frames, pixels mixed with files: it says which
        parts = [
            load_stereo_records(n, r, split, **dataset_reader_options(n, args))
            for n, r in zip(names, roots, strict=True)
        ]
        records = parts[0] if len(parts) == 1 else mix_datasets(parts, args.dataset_weights, seed=args.seed)
    records, bad = without_bad_samples(records, "training", args)
    if len(records) == 0:
        raise UsageError(f"no usable samples in {names} ({split}) after dropping {bad} bad sample(s)")
    return records, bad


def training_augmentation(args: argparse.Namespace) -> StereoAugmentation:
    crop_size = tuple(args.crop_size)
    if args.no_augmentation:
        return StereoAugmentation(crop_size=crop_size, color_jitter=None, erase_prob=0.0, scale_prob=0.0)
    return StereoAugmentation(crop_size=crop_size, color_jitter=ColorJitter())


def config_overrides(args: argparse.Namespace) -> dict:
    """The config fields the command line sets ([`CONFIG_FLAGS`]), over the model's or the config file's."""
    options = {name: getattr(args, name) for name in CONFIG_FLAGS if getattr(args, name) is not None}
    if options.get("loss_robust_scale") == NO_ROBUST_SCALE:
        options["loss_robust_scale"] = None
    return options


def flag_text(name: str, value) -> str:
    """A flag as given on the command line, from its value in training_args.json (a switch: set or not; None: not
    given)."""
    if isinstance(value, bool) or value is None:
        return f"--{name}" if value else f"without --{name}"
    if isinstance(value, list):
        value = " ".join("=".join(map(str, item)) if isinstance(item, list) else str(item) for item in value)
    return f"--{name} {value}"


def check_resumed_flags(checkpoint: Path, args: argparse.Namespace) -> None:
    """
    A resumed run continues the run it resumes: every flag but [`RESUME_MAY_CHANGE`] must be as in that run's
    training_args.json. (The restored scheduler would silently override a new learning rate, a changed set of
    trained parameters fails to load the optimiser's state, and the rest change what the weights become.) Flags the
    file does not have (a run of an older version) are not compared.
    """
    saved_args = checkpoint.parent / TRAINING_ARGS_NAME
    if not saved_args.is_file():
        return
    saved = json.loads(saved_args.read_text())
    given = json.loads(json.dumps(vars(args)))  # tuples as lists, as the file has them
    changed = [
        name for name in saved if name in given and name not in RESUME_MAY_CHANGE and saved[name] != given[name]
    ]
    if changed:
        listed = ", ".join(f"{flag_text(name, saved[name])} (now {flag_text(name, given[name])})" for name in changed)
        raise UsageError(
            f"{checkpoint} was trained with other flags: {listed}; resume with the flags of that run ({saved_args}): only "
            "where and how often it saves, evaluates and logs, and its time budget may change"
        )


def load_config(args: argparse.Namespace) -> ViTAStereoConfig:
    source = args.model_name_or_path or args.config_name
    with refused_input(f"cannot load a config from {source}: "):
        return ViTAStereoConfig.from_pretrained(source, **config_overrides(args))


def load_model(args: argparse.Namespace) -> ViTAStereoModel:
    if args.model_name_or_path:
        with refused_input(f"cannot load a model from {args.model_name_or_path}: "):
            return ViTAStereoModel.from_pretrained(args.model_name_or_path, **config_overrides(args))
    return ViTAStereoModel(load_config(args))


def metrics_max_disparity(args: argparse.Namespace, config: ViTAStereoConfig) -> float:
    """The ground-truth limit of the evaluation metrics."""
    return args.eval_max_disparity or config.max_disparity


def earlier_run(output_dir: Path) -> list[Path]:
    """
    What an earlier run left in `output_dir` that this one could be mistaken for: its models, its checkpoints
    (complete or not), half-written folders, its log, flags and tracker logs.
    """
    if not output_dir.is_dir():
        return []
    return sorted(
        path
        for path in output_dir.iterdir()
        if path.name in RUN_LOGS + RUN_MODELS
        or CHECKPOINT_PATTERN.match(path.name)
        or path.name.startswith((".partial-", ".previous-"))
    )


def prepare_fresh_start(output_dir: Path, args: argparse.Namespace, accelerator: Accelerator) -> None:
    """
    Before a run that starts afresh, clears what an earlier run left in `output_dir`: everything with
    --overwrite_output_dir; with --resume_from_checkpoint latest and no checkpoint or model to continue, the log of
    a run that failed before its first checkpoint; always, the files of a run that trained no step. Otherwise
    (models, checkpoints or a training log of an earlier run) refuses, saying which flag to pass. Call on every
    process.
    """
    earlier = earlier_run(output_dir)
    if not earlier:
        return
    listed = ", ".join(path.name for path in earlier)
    results = [path for path in earlier if path.name in RUN_MODELS or CHECKPOINT_PATTERN.match(path.name)]
    trained = results or (output_dir / TRAIN_LOG_NAME).exists()
    if args.overwrite_output_dir:
        reason = "--overwrite_output_dir"
    elif args.resume_from_checkpoint == "latest" and not results:
        reason = "--resume_from_checkpoint latest found no checkpoint"
    elif not trained:
        reason = "the earlier run trained no step"
    else:
        if checkpoint_dirs(output_dir):
            advice = "pass --resume_from_checkpoint latest to continue it, or --overwrite_output_dir to start afresh"
        else:
            advice = "it has no complete checkpoint to continue from; pass --overwrite_output_dir to start afresh"
        raise UsageError(
            f"{output_dir} holds an earlier run ({listed}); {advice} (removes them), or choose another --output_dir"
        )
    accelerator.wait_for_everyone()  # every process has looked before anything is removed
    if accelerator.is_main_process:
        for path in earlier:
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink()
        logger.warning(f"{reason}: starting afresh; removed the earlier run's {listed} from {output_dir}")
    accelerator.wait_for_everyone()


def keep_log_until(path: Path, step: int) -> None:
    """Drops log lines of steps after `step` (written after the checkpoint a resumed run starts from)."""
    if path.exists():
        lines = [line for line in path.read_text().splitlines() if json.loads(line)["step"] <= step]
        path.write_text("".join(line + "\n" for line in lines))


def warn_if_smaller_than_the_crop(records: datasets.Dataset, crop_size: tuple[int, int]) -> None:
    """Warns, from the first training sample, when the samples are smaller than `crop_size`: the augmentation then
    enlarges each one to fit the crop (its disparities alike), beyond its own random scaling."""
    try:
        height, width = decode_record(records[0]).size
    except StereoSampleError:  # the transform reports it (or skips it) where it is used
        return
    factor = max(crop_size[0] / height, crop_size[1] / width)
    if factor > 1:
        logger.warning(
            f"{records[0]['dataset']} {records[0]['frame_id']} is {height}x{width}, smaller than --crop_size "
            f"{crop_size[0]} {crop_size[1]}: samples that size are enlarged (up to {factor:.2f}x) to fit the crop (their "
            "disparities alike) before they are cropped; a --crop_size within the images trains at their own scale",
            main_process_only=True,
        )


def build_train_loader(
    args: argparse.Namespace, config: ViTAStereoConfig, accelerator: Accelerator
) -> tuple[torch.utils.data.DataLoader, StereoTransform, int, int]:
    """
    The training loader (seeded order per epoch), its transform (for `set_epoch`), the number of samples left out
    for missing files and for ground truth without a valid pixel.
    """
    records, missing = load_records(args.dataset, args.data_root, args.train_split, args)
    records, no_ground_truth = records_with_ground_truth(records, config.max_disparity, "training", accelerator)
    if len(records) == 0:
        raise UsageError(f"no training sample of {args.dataset} has a valid ground-truth pixel")
    warn_if_smaller_than_the_crop(records, args.crop_size)
    transform = StereoTransform(training_augmentation(args), seed=args.seed, skip_bad_samples=args.skip_bad_samples)
    dataset = with_stereo_transform(records, transform)
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=args.per_device_train_batch_size,
        sampler=EpochSampler(len(dataset), seed=args.seed),
        # Each iterator draws its workers' base seed from this generator; without one it would draw from torch's
        # global generator, which stochastic depth draws from and Accelerate checkpoints: a run resumed mid-epoch
        # (one more iterator, created after the state is restored) would then drop other paths than the run it
        # continues. The workers draw nothing from their seeds: the augmentation is keyed by (seed, epoch, index).
        generator=torch.Generator().manual_seed(args.seed),
        collate_fn=collate_stereo_batch,
        num_workers=args.dataloader_num_workers,
        drop_last=True,
    )
    return loader, transform, missing, no_ground_truth


def build_stream_loader(args: argparse.Namespace, accelerator: Accelerator) -> Callable[[int], Iterator[dict]]:
    """
    --streaming: `batches(start)`, this process's training batches on its device from its `start`-th sample on
    (its samples of the earlier steps: `global_step * batch size * accumulation steps`), in the order an
    uninterrupted run takes them.
    """
    stream = stream_stereo_rows(args.data_root[0], args.train_split)
    transform = StereoTransform(training_augmentation(args), seed=args.seed, skip_bad_samples=args.skip_bad_samples)

    def batches(start: int) -> Iterator[dict]:
        samples = StreamingStereoDataset(
            stream,
            transform,
            args.seed,
            args.shuffle_buffer,
            accelerator.process_index,
            accelerator.num_processes,
            start,
        )
        # Its own generator, as the map-style loader's: the global one is checkpointed and drawn from by the model.
        loader = torch.utils.data.DataLoader(
            samples,
            batch_size=args.per_device_train_batch_size,
            collate_fn=collate_stereo_batch,
            generator=torch.Generator().manual_seed(args.seed),
        )
        return (send_to_device(batch, accelerator.device) for batch in loader)

    return batches


def build_eval_loader(
    args: argparse.Namespace, config: ViTAStereoConfig, accelerator: Accelerator
) -> torch.utils.data.DataLoader | None:
    """One pair per batch from the evaluation split (pairs with ground truth only); None without evaluation."""
    if not args.eval_steps:
        return None
    name, root = args.eval_dataset or args.dataset[0], args.eval_data_root or args.data_root[0]
    try:
        records = load_stereo_records(name, root, "eval", **dataset_reader_options(name, args))
    except ValueError as error:
        if args.eval_dataset:
            raise
        logger.warning(f"no evaluation during training: {error}")
        return None
    if args.max_eval_samples:
        records = records.select(range(min(args.max_eval_samples, len(records))))
    records, _ = without_bad_samples(records, "evaluation", args)
    records, _ = records_with_ground_truth(records, metrics_max_disparity(args, config), "evaluation", accelerator)
    if len(records) == 0:
        logger.warning(f"no evaluation during training: no {name} evaluation pair has valid ground truth")
        return None
    transform = StereoTransform(skip_bad_samples=args.skip_bad_samples)
    return torch.utils.data.DataLoader(
        records.with_transform(transform), batch_size=1, collate_fn=collate_stereo_batch
    )


def build_model_and_optimizer(args: argparse.Namespace, max_steps: int):
    """The model with the paper's freeze, AdamW over what stays trainable, and the one-cycle schedule."""
    model = load_model(args)
    trainable = args.num_trainable_backbone_layers
    model.freeze_backbone(len(model.backbone.encoder.layer) if trainable == -1 else trainable)
    if args.train_refinement_only:
        model.freeze_initial_estimate()
    if model.freeze_confidence_head():
        logger.warning(
            "the model's learned confidence head is not trained by the disparity loss and stays as it is; it reads the "
            "final disparity, so refit it on the trained model: python scripts/train_confidence_head.py --model "
            f"{Path(args.output_dir) / 'final'} --overwrite (docs/inference.md)",
            main_process_only=True,
        )
    if not args.train_batch_norm:
        model.freeze_batch_norm()
    model.train()
    if args.channels_last:
        model.to_channels_last()
    with refused_input():  # a prefix that names no trainable parameter
        groups = parameter_groups(model, args.learning_rate, dict(args.learning_rate_scale))
    optimizer = torch.optim.AdamW(groups, lr=args.learning_rate, weight_decay=args.weight_decay, eps=args.adam_epsilon)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer,
        max_lr=[group["lr"] for group in groups],
        total_steps=max_steps,
        pct_start=args.warmup_fraction,
        cycle_momentum=False,
        anneal_strategy="linear",
    )
    return model, optimizer, scheduler


def evaluate(model, eval_loader, accelerator: Accelerator, args: argparse.Namespace) -> dict:
    config = accelerator.unwrap_model(model).config
    metrics = StereoMetrics(max_disparity=metrics_max_disparity(args, config))
    rows = evaluate_stereo(model, eval_loader, accelerator, metrics, args.eval_iterations)
    results = metrics.compute()
    results["seconds_per_pair"] = seconds_per_pair(rows)
    results["bad_samples"] = sum(row["error"] is not None for row in rows)
    results["no_ground_truth"] = sum(row.get("no_ground_truth", False) for row in rows)
    return results


def append_to_log(accelerator: Accelerator, path: Path, entry: dict) -> None:
    if accelerator.is_main_process:
        with path.open("a") as log:
            log.write(json.dumps(entry) + "\n")


def log_train_step(accelerator: Accelerator, log_path: Path, state: TrainingState, epoch: int, result) -> None:
    """One optimisation step's line in `train_log.jsonl` and the trackers."""
    entry = {"step": state.global_step, "epoch": epoch, "loss": result.loss}
    entry.update(learning_rate=result.learning_rate, skipped=result.skipped, frames=result.frame_ids)
    entry.update(no_ground_truth=len(result.no_ground_truth))
    append_to_log(accelerator, log_path, entry)
    scalars = {"learning_rate": result.learning_rate} | ({} if result.skipped else {"loss": result.loss})
    accelerator.log(scalars, step=state.global_step)


def maybe_evaluate(model, eval_loader, accelerator: Accelerator, args, state: TrainingState, done: bool) -> None:
    """
    Every `--eval_steps` and at the last step: evaluates, logs the metrics, and saves `best/` when the EPE is finite
    and the best so far.
    """
    if eval_loader is None or not (state.global_step % args.eval_steps == 0 or done):
        return
    output_dir = Path(args.output_dir)
    results = evaluate(model, eval_loader, accelerator, args)
    append_to_log(accelerator, output_dir / TRAIN_LOG_NAME, {"step": state.global_step, "eval": results})
    accelerator.log({f"eval/{k}": v for k, v in results.items()}, step=state.global_step)
    logger.info(f"step {state.global_step}: {json.dumps(results)}", main_process_only=True)
    epe = results["epe_all"]
    if not math.isfinite(epe):
        logger.warning(
            f"step {state.global_step}: evaluation EPE is {epe}; best/ is chosen on finite EPEs only and stays as it "
            "was",
            main_process_only=True,
        )
    elif state.best_epe is None or epe < state.best_epe:
        state.best_epe, state.best_step = epe, state.global_step
        save_pretrained_atomically(accelerator, model, output_dir / "best")


def maybe_checkpoint(accelerator: Accelerator, args, state: TrainingState, local_bad_samples: int, done: bool) -> int:
    """
    Every `--checkpointing_steps` and at the last step: adds every process's bad-sample count to the state, saves a
    checkpoint and prunes old ones. Returns this process's bad samples not yet counted (0 after a checkpoint).
    """
    if not ((args.checkpointing_steps and state.global_step % args.checkpointing_steps == 0) or done):
        return local_bad_samples
    state.bad_samples += int(accelerator.reduce(torch.tensor(local_bad_samples, device=accelerator.device)))
    save_checkpoint(accelerator, args.output_dir, state)
    if accelerator.is_main_process and args.checkpoints_total_limit:
        prune_checkpoints(args.output_dir, args.checkpoints_total_limit)
    return 0


def stop_if_the_launcher_died(accelerator: Accelerator, launcher: LauncherWatch, state: TrainingState) -> None:
    """Stops every worker together, after the step they are in, once their launcher has exited (`kill -9`)."""
    if any_process(accelerator, launcher.launcher_died()):
        raise SystemExit(
            f"step {state.global_step}: the launcher (process {launcher.launcher_pid}) has died; stopping this worker "
            "(resume with --resume_from_checkpoint latest)"
        )


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    logging.basicConfig(format="%(asctime)s %(levelname)s %(name)s: %(message)s", level=logging.INFO)
    output_dir, log_path = Path(args.output_dir), Path(args.output_dir) / TRAIN_LOG_NAME
    accelerator = Accelerator(
        gradient_accumulation_steps=args.gradient_accumulation_steps,
        log_with=None if args.report_to == "none" else args.report_to,
        project_dir=str(output_dir),
        step_scheduler_with_optimizer=False,  # stepped once per optimisation step, whatever the process count
        **({} if args.mixed_precision is None else {"mixed_precision": args.mixed_precision}),
    )
    set_seed(args.seed)
    with refused_input("--resume_from_checkpoint: "):
        checkpoint = resolve_checkpoint(output_dir, args.resume_from_checkpoint)
    if checkpoint is None:
        prepare_fresh_start(output_dir, args, accelerator)
    else:
        check_resumed_flags(checkpoint, args)

    config = load_config(args)
    if args.streaming:  # one endless pass over the stream, resumed by counting samples
        stream_batches, missing, no_ground_truth = build_stream_loader(args, accelerator), 0, 0
        steps_per_epoch, train_size = args.max_steps, "streamed"
    else:
        train_loader, transform, missing, no_ground_truth = build_train_loader(args, config, accelerator)
        train_loader = accelerator.prepare(train_loader)
        steps_per_epoch, train_size = len(train_loader) // args.gradient_accumulation_steps, len(train_loader.dataset)
    eval_loader = build_eval_loader(args, config, accelerator)
    if steps_per_epoch == 0:
        raise UsageError(
            f"{train_size} training samples do not fill one step of "
            f"{args.per_device_train_batch_size} x {accelerator.num_processes} processes x "
            f"{args.gradient_accumulation_steps} accumulation steps"
        )
    max_steps = args.max_steps or math.ceil(args.num_train_epochs * steps_per_epoch)
    model, optimizer, scheduler = accelerator.prepare(*build_model_and_optimizer(args, max_steps))
    if eval_loader is not None:
        eval_loader = accelerator.prepare(eval_loader)

    state = TrainingState(bad_samples=missing, no_ground_truth_samples=no_ground_truth)
    if checkpoint is not None:
        accelerator.load_state(str(checkpoint))
        state = TrainingState.load(checkpoint / TRAINING_STATE_NAME)
        if scheduler.scheduler.total_steps != max_steps:
            raise UsageError(
                f"{checkpoint} was trained for {scheduler.scheduler.total_steps} steps; resume with the flags of that "
                f"run (--max_steps / --num_train_epochs, batch size, processes), not {max_steps} steps"
            )
        logger.info(f"resumed from {checkpoint} at step {state.global_step}", main_process_only=True)
    if accelerator.is_main_process:
        output_dir.mkdir(parents=True, exist_ok=True)
        if checkpoint is None or not (output_dir / TRAINING_ARGS_NAME).exists():  # a fresh run, or resumed elsewhere
            (output_dir / TRAINING_ARGS_NAME).write_text(json.dumps(vars(args), indent=2) + "\n")
        keep_log_until(log_path, state.global_step)
    accelerator.init_trackers(
        TRACKER_PROJECT,
        config={k: v if isinstance(v, int | float | str | bool) else str(v) for k, v in vars(args).items()},
    )
    trainer = GuardedOptimizationStep(
        accelerator,
        model,
        optimizer,
        scheduler,
        max_grad_norm=args.max_grad_norm,
        nan_policy=args.nan_policy,
        num_iterations=args.num_iterations,
    )
    logger.info(
        f"{train_size} training pairs, {steps_per_epoch} steps per epoch, {max_steps} steps, global "
        f"batch {args.per_device_train_batch_size * accelerator.num_processes * args.gradient_accumulation_steps}",
        main_process_only=True,
    )

    progress = tqdm(total=max_steps, initial=state.global_step, disable=not accelerator.is_local_main_process)
    launcher = LauncherWatch()
    deadline = None if args.max_train_minutes is None else time.monotonic() + 60 * args.max_train_minutes
    out_of_time = False
    local_bad_samples = 0
    warn_about_crops = CropWarnings()
    while state.global_step < max_steps and not out_of_time:
        # Resuming mid-epoch: skip the batches this epoch has used; the order is seeded by the epoch.
        epoch, steps_done = divmod(state.global_step, steps_per_epoch)
        used_batches = steps_done * args.gradient_accumulation_steps
        if args.streaming:
            loader = stream_batches(used_batches * args.per_device_train_batch_size)
        else:
            loader = epoch_batches(accelerator, train_loader, transform, epoch, used_batches)
        micro_batches_left = steps_per_epoch * args.gradient_accumulation_steps - used_batches
        for _, batch in zip(range(micro_batches_left), loader, strict=False):  # leftovers that fill no step: unused
            local_bad_samples += len(batch["bad_samples"])
            for message in batch["bad_samples"]:
                logger.warning(f"skipping a bad sample: {message}", main_process_only=False)
            result = trainer.micro_batch(batch, state.global_step + 1)  # None until the accumulation fills a step
            if result is None:
                continue
            state.global_step += 1
            state.skipped_steps += result.skipped
            state.no_ground_truth_samples += len(result.no_ground_truth)
            warn_about_crops(result.no_ground_truth)
            # One process past the deadline stops them all, at the same step.
            out_of_time = deadline is not None and bool(
                accelerator.reduce(torch.tensor(int(time.monotonic() > deadline), device=accelerator.device), "max")
            )
            done = state.global_step >= max_steps or out_of_time
            progress.update(1)
            progress.set_postfix(loss=result.loss, lr=result.learning_rate)
            log_train_step(accelerator, log_path, state, epoch, result)
            maybe_evaluate(model, eval_loader, accelerator, args, state, done)
            local_bad_samples = maybe_checkpoint(accelerator, args, state, local_bad_samples, done)
            if done:
                break
            stop_if_the_launcher_died(accelerator, launcher, state)
    progress.close()
    if out_of_time:
        logger.info(
            f"--max_train_minutes {args.max_train_minutes}: stopped at step {state.global_step} of {max_steps} "
            "(resume with --resume_from_checkpoint latest)",
            main_process_only=True,
        )

    save_pretrained_atomically(accelerator, model, output_dir / "final")
    accelerator.end_training()
    logger.info(
        f"done: {state.global_step} steps ({state.skipped_steps} skipped), {state.bad_samples} bad sample(s) "
        f"skipped, {state.no_ground_truth_samples} without valid ground truth left out, best EPE {state.best_epe} "
        f"at step {state.best_step}; saved {output_dir / 'final'}",
        main_process_only=True,
    )


if __name__ == "__main__":
    run_script(main)  # a refusal, before training changed anything: one line, exit code 2
