"""
Pieces of the ViTAStereo training loop on Accelerate, shared by `examples/finetune_kitti.py` and the tests.

- [`EpochSampler`]: a shuffle per epoch from `(seed, epoch)`, the same on every process and after a resume;
  [`epoch_batches`]: an epoch's batches from the prepared loader, resumed mid-epoch if need be, in that order.
- [`GuardedOptimizationStep`]: forward and backward of each micro-batch under `accelerator.accumulate`, a NaN / inf
  guard decided the same on every process before anything touches the weights, gradient clipping, the optimiser and
  scheduler steps.
- [`save_checkpoint`] (atomic: written to a hidden folder, then renamed), [`find_latest_checkpoint`] (only complete
  checkpoints), [`TrainingState`] (step counters saved in each checkpoint).
- Batches are padded for the model by [`~vitas_hf.ViTAStereoImageProcessor.pad`], as in evaluation
  ([`~vitas_hf.evaluation.evaluate_stereo`]) and the pipeline: one implementation.
- [`calibrate_batch_norm`]: running statistics of a part's BatchNorms measured on training data, for a model whose
  BatchNorms were frozen at their initial statistics (docs/training.md, "Does the refinement learn?").
- [`LauncherWatch`]: notices that the launcher (`accelerate launch`, `torchrun`) of a worker process has died.

Why not Accelerate's own pieces:
- `ProjectConfiguration(automatic_checkpoint_naming=True, total_limit=...)`: its `save_state` writes straight into
  `checkpoints/checkpoint_<save count>` (no hidden folder to rename) after deleting the oldest checkpoint, and its
  `load_state` resumes from the highest-numbered folder, complete or not: neither atomicity nor "resume only from a
  complete checkpoint" would hold.
- `DataLoaderConfiguration(use_seedable_sampler=True)`: it pickles the sampler, with its data source, into every
  checkpoint (`sampler.bin`) and `load_state` then requires that file, so no checkpoint written before (the run in
  progress's included) could be resumed; its order is the same kind of seeded shuffle per epoch as [`EpochSampler`].
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import warnings
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from accelerate import Accelerator
from accelerate.logging import get_logger
from accelerate.utils import gather_object

from .ground_truth import drop_samples_without_ground_truth
from .image_processing_vitastereo import ViTAStereoImageProcessor
from .permissions import apply_umask_mode

logger = get_logger(__name__)

CHECKPOINT_PATTERN = re.compile(r"^checkpoint-(\d+)$")
TRAINING_STATE_NAME = "training_state.json"
NAN_POLICIES = ("skip", "stop")


class NonFiniteLossError(RuntimeError):
    """A NaN or infinite training loss under `nan_policy="stop"`."""


class EpochSampler(torch.utils.data.Sampler[int]):
    """
    A random order of `num_samples` indices per epoch, drawn from `numpy.random.default_rng((seed, epoch))`: the
    same on every process (Accelerate then shards the batches) and for a resumed run. Call `set_epoch` before
    iterating.
    """

    def __init__(self, num_samples: int, seed: int = 0):
        self.num_samples = num_samples
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.num_samples

    def __iter__(self) -> Iterator[int]:
        return iter(np.random.default_rng((self.seed, self.epoch)).permutation(self.num_samples).tolist())


def epoch_batches(
    accelerator: Accelerator,
    train_loader: torch.utils.data.DataLoader,
    transform: Any,
    epoch: int,
    skip_batches: int = 0,
) -> torch.utils.data.DataLoader:
    """
    The batches of `epoch` from the prepared `train_loader` (over an [`EpochSampler`]), without its first
    `skip_batches` (those a resumed run trained on before its checkpoint); `transform` (a
    [`~vitas_hf.data.transforms.StereoTransform`]) draws that epoch's augmentation.

    `accelerator.skip_first_batches` returns a new loader over the same sampler whose epoch counter starts at 0, and
    iterating it sets that counter as the epoch of the sampler it reaches: with one process, the shared
    [`EpochSampler`] (several processes add a wrapper that stops it short). Its epoch is set here too, so that a
    run resumed inside epoch 1 or later goes on in that epoch's order, not epoch 0's.
    """
    transform.set_epoch(epoch)
    train_loader.set_epoch(epoch)
    if not skip_batches:
        return train_loader
    loader = accelerator.skip_first_batches(train_loader, skip_batches)
    loader.set_epoch(epoch)
    return loader


@dataclass
class TrainingState:
    """The counters a checkpoint needs besides model, optimiser, scheduler and RNG states (saved as JSON)."""

    global_step: int = 0
    skipped_steps: int = 0
    bad_samples: int = 0
    no_ground_truth_samples: int = 0
    best_epe: float | None = None
    best_step: int | None = None

    def save(self, path: str | os.PathLike) -> None:
        Path(path).write_text(json.dumps(asdict(self), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike) -> TrainingState:
        return cls(**json.loads(Path(path).read_text()))


def checkpoint_dirs(output_dir: str | os.PathLike) -> list[tuple[int, Path]]:
    """Complete checkpoints `checkpoint-<step>` (with their training state) in `output_dir`, by step."""
    found = []
    for path in Path(output_dir).glob("checkpoint-*"):
        match = CHECKPOINT_PATTERN.match(path.name)
        if match and (path / TRAINING_STATE_NAME).is_file():
            found.append((int(match.group(1)), path))
    return sorted(found)


def find_latest_checkpoint(output_dir: str | os.PathLike) -> Path | None:
    """The complete checkpoint with the highest step; half-written folders (hidden, no training state) never count."""
    found = checkpoint_dirs(output_dir)
    return found[-1][1] if found else None


def resolve_checkpoint(output_dir: str | os.PathLike, resume_from_checkpoint: str | None) -> Path | None:
    """
    `"latest"`: the latest complete checkpoint in `output_dir` (None if there is none, to start afresh); a path: that
    checkpoint, which must be complete.
    """
    if resume_from_checkpoint is None:
        return None
    if resume_from_checkpoint == "latest":
        return find_latest_checkpoint(output_dir)
    path = Path(resume_from_checkpoint)
    if not path.exists():
        raise FileNotFoundError(
            f"{path}: no such checkpoint folder (give 'latest' or a run's checkpoint-<step> folder)"
        )
    if not (path / TRAINING_STATE_NAME).is_file():
        raise FileNotFoundError(f"{path} is not a complete checkpoint (no {TRAINING_STATE_NAME} in it)")
    return path


def save_checkpoint(accelerator: Accelerator, output_dir: str | os.PathLike, state: TrainingState) -> Path:
    """
    `accelerator.save_state` into `output_dir/checkpoint-<step>`, atomically: every process writes into a hidden
    `.partial-checkpoint-<step>` folder, the main process adds the training state last and renames the folder. A crash
    before the rename leaves only the hidden folder, which [`find_latest_checkpoint`] ignores. Call on every process.
    """
    output_dir = Path(output_dir)
    final = output_dir / f"checkpoint-{state.global_step}"
    partial = output_dir / f".partial-checkpoint-{state.global_step}"
    if accelerator.is_main_process and partial.exists():
        shutil.rmtree(partial)  # left over from a crash
    accelerator.wait_for_everyone()
    accelerator.save_state(str(partial))
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        apply_umask_mode(partial)
        state.save(partial / TRAINING_STATE_NAME)
        if final.exists():  # only when the caller allowed overwriting a previous run's checkpoint of this step
            shutil.rmtree(final)
        os.replace(partial, final)
    accelerator.wait_for_everyone()
    return final


def save_pretrained_atomically(
    accelerator: Accelerator,
    model: torch.nn.Module,
    path: str | os.PathLike,
    image_processor: ViTAStereoImageProcessor | None = None,
) -> Path:
    """
    `save_pretrained` of the unwrapped model and of its image processor (by default
    [`~vitas_hf.ViTAStereoImageProcessor.for_model`]: `AutoImageProcessor.from_pretrained(path)` then works) into
    `path`, replacing an earlier save there only once the new one is complete (written to a hidden sibling folder,
    then renamed). Call on every process.
    """
    path = Path(path)
    partial, previous = path.with_name(f".partial-{path.name}"), path.with_name(f".previous-{path.name}")
    if accelerator.is_main_process:
        for leftover in (partial, previous):
            if leftover.exists():
                shutil.rmtree(leftover)
    accelerator.wait_for_everyone()
    unwrapped = accelerator.unwrap_model(model)
    unwrapped.save_pretrained(partial, is_main_process=accelerator.is_main_process, save_function=accelerator.save)
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        (image_processor or ViTAStereoImageProcessor.for_model(unwrapped.config)).save_pretrained(partial)
        if path.exists():
            os.replace(path, previous)
        os.replace(partial, path)
        if previous.exists():
            shutil.rmtree(previous)
    accelerator.wait_for_everyone()
    return path


def prune_checkpoints(output_dir: str | os.PathLike, keep: int) -> list[Path]:
    """Deletes all but the `keep` latest complete checkpoints; returns the deleted folders."""
    deleted = [path for _, path in checkpoint_dirs(output_dir)[:-keep]] if keep > 0 else []
    for path in deleted:
        shutil.rmtree(path)
    return deleted


def batch_norms_of(module: torch.nn.Module) -> list[torch.nn.modules.batchnorm._BatchNorm]:
    """The BatchNorm layers inside `module`."""
    return [m for m in module.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]


def at_initial_statistics(norm: torch.nn.modules.batchnorm._BatchNorm) -> bool:
    """Whether a BatchNorm still holds the running statistics it was built with (mean 0, variance 1, no batch
    tracked): frozen from its initialisation, it normalises nothing and only scales and shifts."""
    return (
        norm.running_mean is not None
        and int(norm.num_batches_tracked) == 0
        and bool(torch.all(norm.running_mean == 0))
        and bool(torch.all(norm.running_var == 1))
    )


@torch.no_grad()
def calibrate_batch_norm(model: torch.nn.Module, part: torch.nn.Module, batches: Iterator[dict[str, Any]]) -> int:
    """
    Measures the running statistics of every BatchNorm in `part` (a module of `model`) on `batches`, then leaves them
    fixed: the statistics are reset and averaged over all the batches (`momentum=None`), each BatchNorm normalising
    by its batch's statistics meanwhile, as in training mode; the rest of the model runs in eval mode and nothing
    else changes (no gradient, no other buffer). The model is left in the mode it was in, its BatchNorms with their
    momentum restored.

    This is for a model trained with its BatchNorms frozen at their initial statistics (the released recipe's
    freeze): they then only scale and shift, and the activations of a deep part can grow far beyond the range of the
    gates that read them. The new statistics change the function of `part`: train after calibrating.

    Args:
        model: called as `model(**batch, num_iterations=1)`.
        part: the module whose BatchNorms are measured (e.g. `model.backend.cnet`).
        batches: model inputs (`pixel_values_left`, `pixel_values_right`, ...).

    Returns:
        The number of pairs measured.
    """
    norms = batch_norms_of(part)
    if not norms:
        raise ValueError(f"{type(part).__name__} has no BatchNorm to calibrate")
    was_training, momenta = model.training, [norm.momentum for norm in norms]
    model.eval()
    for norm in norms:
        norm.reset_running_stats()
        norm.momentum = None  # a cumulative average over the batches
        norm.train()
    pairs = 0
    try:
        for batch in batches:
            model(**batch, num_iterations=1)
            pairs += len(batch["pixel_values_left"])
    finally:
        for norm, momentum in zip(norms, momenta, strict=True):
            norm.momentum = momentum
        model.train(was_training)
    if pairs == 0:
        raise ValueError("calibrate_batch_norm got no batch")
    return pairs


def parameter_groups(
    model: torch.nn.Module, learning_rate: float, scales: dict[str, float] | None = None
) -> list[dict[str, Any]]:
    """
    The optimiser's parameter groups of `model`'s trainable parameters: those whose name starts with a prefix of
    `scales` (the first that matches, in order) learn at `learning_rate * scales[prefix]`, the others at
    `learning_rate`. A learning rate per part: for instance `{"backend.cnet.": 0.02,
    "backend.context_zqr_convs.": 0.02}` keeps IGEV's context network from saturating the GRU gates through its
    gate biases while the rest of the refinement learns (docs/training.md, "Does the refinement learn?").

    Returns:
        Groups `{"params": [...], "lr": ..., "name": prefix or "rest"}`, "rest" (at `learning_rate`, the rate a
        training step reports) first, those with no parameter left out.

    Raises:
        ValueError: a prefix matches no trainable parameter, or a scale is not a positive number.
    """
    scales = dict(scales or {})
    for prefix, scale in scales.items():
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"the learning-rate scale of {prefix!r} must be a positive number, got {scale}")
    # keyed by prefix, None for the unscaled rest: a prefix may be any string, "rest" too
    members: dict[str | None, list[torch.nn.Parameter]] = {None: []} | {prefix: [] for prefix in scales}
    for name, parameter in model.named_parameters():
        if parameter.requires_grad:
            members[next((prefix for prefix in scales if name.startswith(prefix)), None)].append(parameter)
    for prefix in scales:
        if not members[prefix]:
            raise ValueError(f"no trainable parameter's name starts with {prefix!r}")
    return [
        {
            "params": parameters,
            "lr": learning_rate * scales.get(prefix, 1.0),
            "name": "rest" if prefix is None else prefix,
        }
        for prefix, parameters in members.items()
        if parameters
    ]


def any_process(accelerator: Accelerator, flag: bool) -> bool:
    """Whether `flag` is True on at least one process (a collective: call it on every process)."""
    flags = accelerator.gather(torch.tensor([int(flag)], device=accelerator.device))
    return bool(flags.any().item())


class LauncherWatch:
    """
    Notices that the launcher of this worker process has died, e.g. after `kill -9` of `accelerate launch` (with
    several processes) or `torchrun`: their workers run in sessions of their own, so they outlive a killed launcher
    and would train on. A dead parent shows as a changed parent process id (the orphan is re-parented).

    Only workers of torchrun's elastic agent (`TORCHELASTIC_RUN_ID` set) are watched, since there the parent is the
    launcher; a script started directly never stops because the shell that started it exited.
    """

    def __init__(self):
        self.launcher_pid = os.getppid() if "TORCHELASTIC_RUN_ID" in os.environ else None

    def launcher_died(self) -> bool:
        """Whether the launcher this process was started by has exited."""
        return self.launcher_pid is not None and os.getppid() != self.launcher_pid


@dataclass
class StepResult:
    """
    What one optimisation step did: `loss` (mean over its micro-batches and processes; None if skipped), the frames
    it trained on and, in `no_ground_truth`, the `(dataset, frame_id)` of samples left out for having no valid
    ground-truth pixel (both over every process).
    """

    loss: float | None
    learning_rate: float
    skipped: bool
    reason: str | None = None
    frame_ids: list[str] = field(default_factory=list)
    no_ground_truth: list[tuple[str, str]] = field(default_factory=list)


class GuardedOptimizationStep:
    """
    Runs micro-batches through the model and steps the optimiser once per accumulation window, under a NaN guard.

    Call [`~GuardedOptimizationStep.micro_batch`] for each batch of the (prepared) dataloader; it returns a
    [`StepResult`] when a window ends, else None. A window is skipped as a whole (gradients zeroed, no optimiser
    step; the scheduler still steps so that the schedule stays tied to the step count) when, on any process, a
    batch has no usable sample or the loss is NaN / inf; the check is gathered, so every process decides the same,
    and it happens before `backward`, so a bad loss never reaches the weights. Under `nan_policy="stop"` a non-finite
    loss raises [`NonFiniteLossError`] instead. Samples without a valid ground-truth pixel (below the model's
    `config.max_disparity`) are left out of the forward pass and listed in the result, never trained on as a 0 loss.

    Args:
        accelerator: the run's `Accelerator` (with `gradient_accumulation_steps` set).
        model, optimizer, scheduler: prepared by the accelerator.
        max_grad_norm: clip the gradient norm to this (None or <= 0: no clipping).
        nan_policy: `"skip"` or `"stop"`.
        num_iterations: the back end's refinement iterations (None: `config.train_iterations`).
        image_processor: pads the inputs (by default to the model's `config.padding_multiple`).
    """

    def __init__(
        self,
        accelerator: Accelerator,
        model: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        scheduler: Any,
        max_grad_norm: float | None = 1.0,
        nan_policy: str = "skip",
        num_iterations: int | None = None,
        image_processor: ViTAStereoImageProcessor | None = None,
    ):
        if nan_policy not in NAN_POLICIES:
            raise ValueError(f"nan_policy must be one of {NAN_POLICIES}, got {nan_policy!r}")
        self.accelerator = accelerator
        self.model = model
        self.optimizer = optimizer
        self.scheduler = scheduler
        self.max_grad_norm = max_grad_norm
        self.nan_policy = nan_policy
        self.num_iterations = num_iterations
        config = accelerator.unwrap_model(model).config
        self.image_processor = image_processor or ViTAStereoImageProcessor.for_model(config)
        self.max_disparity = config.max_disparity
        self._losses: list[torch.Tensor] = []
        self._frame_ids: list[str] = []
        self._no_ground_truth: list[tuple[str, str]] = []
        self._problem: str | None = None

    def micro_batch(self, batch: dict[str, Any], step: int) -> StepResult | None:
        """Forward / backward of one batch (`step`: the number of the optimisation step it belongs to, for messages)."""
        batch, no_ground_truth = drop_samples_without_ground_truth(batch, self.max_disparity)
        self._no_ground_truth += no_ground_truth
        self._frame_ids += batch["frame_id"]
        with self.accelerator.accumulate(self.model):
            if any_process(self.accelerator, batch["left"] is None):
                self._problem = self._problem or (
                    "a process had no usable sample in its batch (all unreadable or without valid ground truth)"
                )
            elif self._problem is None:
                self._forward_backward(batch, step)
            if not self.accelerator.sync_gradients:
                return None
            return self._finish_window()

    def _forward_backward(self, batch: dict[str, Any], step: int) -> None:
        inputs = dict(self.image_processor.pad(batch["left"], batch["right"], labels=batch["disparity"]))
        del inputs["resized_sizes"]  # the loss needs no crop; under DDP on GPUs a check of the sizes would sync
        loss = self.model(**inputs, num_iterations=self.num_iterations).loss
        if any_process(self.accelerator, not torch.isfinite(loss.detach()).item()):
            message = f"step {step}: non-finite training loss (local value {loss.item()}, frames {batch['frame_id']})"
            if self.nan_policy == "stop":
                raise NonFiniteLossError(message + "; stopping (use --nan_policy skip to skip such steps)")
            self._problem = message
            return
        self.accelerator.backward(loss)
        self._losses.append(loss.detach())

    def _finish_window(self) -> StepResult:
        learning_rate = self.optimizer.param_groups[0]["lr"]
        if self._problem is None:
            if self.max_grad_norm and self.max_grad_norm > 0:
                self.accelerator.clip_grad_norm_(self.model.parameters(), self.max_grad_norm)
            self.optimizer.step()
            loss = self.accelerator.reduce(torch.stack(self._losses).mean(), reduction="mean").item()
        else:
            logger.warning(f"skipping the optimisation step: {self._problem}", main_process_only=True)
            loss = None
        self.optimizer.zero_grad(set_to_none=True)
        with warnings.catch_warnings():  # a skipped step on purpose still advances the schedule
            warnings.filterwarnings("ignore", message="Detected call of `lr_scheduler.step\\(\\)` before")
            self.scheduler.step()
        frame_ids, no_ground_truth = gather_object(self._frame_ids), gather_object(self._no_ground_truth)
        result = StepResult(loss, learning_rate, self._problem is not None, self._problem, frame_ids, no_ground_truth)
        self._losses, self._frame_ids, self._no_ground_truth, self._problem = [], [], [], None
        return result


__all__ = [
    "EpochSampler",
    "GuardedOptimizationStep",
    "LauncherWatch",
    "NonFiniteLossError",
    "StepResult",
    "TrainingState",
    "any_process",
    "at_initial_statistics",
    "batch_norms_of",
    "calibrate_batch_norm",
    "checkpoint_dirs",
    "epoch_batches",
    "find_latest_checkpoint",
    "parameter_groups",
    "prune_checkpoints",
    "resolve_checkpoint",
    "save_checkpoint",
    "save_pretrained_atomically",
]
