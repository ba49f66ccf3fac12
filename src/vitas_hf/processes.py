"""
`vitas-hf predict` on many processes and machines: under `accelerate launch -m vitas_hf.cli predict ...` (or
torchrun) each process takes its share of the pairs ([`share_of`], Accelerate's `split_between_processes`), runs on
its own device and writes its own pairs; [`gather_summary`] adds the processes' counts into one summary.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any


@dataclass
class PredictSummary:
    """What a `vitas-hf predict` run did, over all its processes."""

    written: int = 0
    failed: list[str] = field(default_factory=list)
    skipped: int = 0
    """Pairs whose outputs were all there already (`--skip-existing`)."""
    seconds: float = 0.0
    """Wall time from the first pair to the last, of the slowest process."""
    processes: int = 1
    iterations: list[int] = field(default_factory=list)
    """The refinement iterations each written pair used, where the run stopped them itself (`--num-iterations
    auto`); empty for a fixed count."""

    def line(self) -> str:
        rate = self.written / self.seconds if self.seconds > 0 else float("nan")
        done = f"{self.written} written, {len(self.failed)} failed"
        skipped = f", {self.skipped} skipped (done before)" if self.skipped else ""
        processes = f" on {self.processes} processes" if self.processes > 1 else ""
        line = f"{done}{skipped} in {self.seconds:.1f} s ({rate:.2f} pairs/s{processes})"
        if self.iterations:
            mean = sum(self.iterations) / len(self.iterations)
            line += f", iterations per pair {mean:.1f} (auto; {min(self.iterations)} to {max(self.iterations)})"
        return line


def launched_state() -> Any | None:
    """
    Accelerate's `PartialState` when this process is one of several (`WORLD_SIZE` > 1), else None; on the CPU
    (`ACCELERATE_USE_CPU`, or a machine without an accelerator) its processes talk through gloo.
    """
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return None
    import torch
    from accelerate import PartialState
    from accelerate.utils import parse_flag_from_env

    return PartialState(cpu=parse_flag_from_env("ACCELERATE_USE_CPU") or not torch.accelerator.is_available())


def share_of(state: Any | None, items: list) -> list:
    """This process's contiguous share of `items` (all of them without `state`); shares differ by one at most."""
    if state is None:
        return list(items)
    with state.split_between_processes(list(items)) as mine:
        return list(mine)


def gather_summary(state: Any | None, summary: PredictSummary) -> PredictSummary:
    """The summaries of every process added up (failed names joined, the longest time), on every process; `skipped`
    is the run's (every process plans alike) and stays as it is."""
    if state is None:
        return summary
    from accelerate.utils import gather_object

    parts = gather_object([summary])
    return PredictSummary(
        written=sum(part.written for part in parts),
        failed=[name for part in parts for name in part.failed],
        skipped=summary.skipped,
        seconds=max(part.seconds for part in parts),
        processes=state.num_processes,
        iterations=[count for part in parts for count in part.iterations],
    )


__all__ = ["PredictSummary", "gather_summary", "launched_state", "share_of"]
