"""
bfloat16 copies of weights, kept from one CPU autocast pass to the next.

`torch.autocast("cpu", torch.bfloat16)` casts every float32 weight of a linear layer or convolution to bfloat16 when
the layer runs, and its own cache of those casts lasts one autocast region: each pass casts, allocates and frees
them again. For ViT-L's 303M backbone parameters that is about 0.4 s of a 5 s pass at 256 x 512 on a 2-core CPU with
native bfloat16 (docs/performance.md, "bfloat16 weights kept between passes"). [`AutocastWeightCache`] makes those
copies once and swaps them in for a pass: the same round-to-nearest cast autocast makes, so the output is the same
bit for bit.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import torch
from torch import nn

from . import hardware

CACHED_MODULES = (
    nn.Linear,
    nn.Conv1d,
    nn.Conv2d,
    nn.Conv3d,
    nn.ConvTranspose1d,
    nn.ConvTranspose2d,
    nn.ConvTranspose3d,
)
"""The layers whose weight and bias autocast casts to bfloat16 (linear layers and convolutions), when their own
`forward` reads them: layers whose weights are read elsewhere (the IGEV back end folds BatchNorms into its
convolutions' weights in float32 first) must not be among the cached modules."""


def applies(device: torch.device | str) -> bool:
    """
    A pass on `device` would cast float32 weights to bfloat16 for nothing: CPU autocast to bfloat16 is on, no
    gradient is recorded, nothing is being traced, and the CPU computes bfloat16 natively (elsewhere the float32
    convolution fallback, [`~vitas_hf.hardware.bfloat16_fallbacks`], reads the float32 weights).
    """
    return (
        torch.device(device).type == "cpu"
        and torch.is_autocast_enabled("cpu")
        and torch.get_autocast_dtype("cpu") == torch.bfloat16
        and not torch.is_grad_enabled()
        and not hardware.is_tracing()
        and hardware.native_bfloat16(device)
    )


@dataclass
class _Copy:
    """A float32 parameter, the state it was copied in, and its bfloat16 copy."""

    parameter: nn.Parameter
    version: int
    data_ptr: int
    copy: torch.Tensor

    def is_current(self, parameter: nn.Parameter) -> bool:
        return (
            parameter is self.parameter
            and parameter._version == self.version
            and parameter.data_ptr() == self.data_ptr
        )


class AutocastWeightCache:
    """
    bfloat16 copies of the float32 weights and biases of the [`CACHED_MODULES`] layers inside some modules, swapped in
    while [`swapped_in`] is active and [`applies`] holds. A copy is made again when its parameter changed since (an
    in-place update such as `load_state_dict`, a new tensor, a new memory layout). The copies take half the float32
    weights' memory, kept between passes (a pass under autocast allocates as much anyway); [`clear`] frees them.
    A copied or pickled cache starts empty.

    While a pass holds the copies, the layers' `weight` and `bias` are those bfloat16 tensors, so one model is not
    run in float32 on one thread while another runs it under autocast (passes under autocast may overlap: the first
    to start swaps the copies in, the last to end swaps the parameters back).
    """

    def __init__(self):
        self._copies: dict[tuple[int, str], _Copy] = {}
        self._lock = threading.Lock()
        self._active = 0
        self._swapped: list[tuple[nn.Module, str, nn.Parameter]] = []

    def __len__(self) -> int:
        """How many tensors are cached."""
        return len(self._copies)

    def __deepcopy__(self, memo: dict) -> AutocastWeightCache:
        return AutocastWeightCache()

    def __reduce__(self):
        return AutocastWeightCache, ()

    def clear(self) -> None:
        """Frees the copies (the next pass under autocast makes them again)."""
        with self._lock:
            if not self._active:
                self._copies.clear()

    @contextlib.contextmanager
    def swapped_in(self, modules: Iterable[nn.Module], device: torch.device | str) -> Iterator[None]:
        """While active, the layers inside `modules` compute with bfloat16 copies, where [`applies`] on `device`."""
        if not applies(device):
            yield
            return
        with self._lock:
            if not self._active:
                self._swap_in(modules)
            self._active += 1
        try:
            yield
        finally:
            with self._lock:
                self._active -= 1
                if not self._active:
                    for module, name, parameter in self._swapped:
                        module._parameters[name] = parameter
                    self._swapped.clear()

    def _swap_in(self, modules: Iterable[nn.Module]) -> None:
        copies = {}  # only the layers of this pass: copies of replaced layers are dropped
        with torch.inference_mode(False), torch.no_grad():  # copies stay normal tensors under inference_mode
            for layer in (m for root in modules for m in root.modules() if isinstance(m, CACHED_MODULES)):
                for name in ("weight", "bias"):
                    parameter = layer._parameters.get(name)
                    if parameter is None or parameter.dtype != torch.float32:
                        continue
                    key = (id(layer), name)
                    cached = self._copies.get(key)
                    if cached is None or not cached.is_current(parameter):
                        cached = _Copy(
                            parameter, parameter._version, parameter.data_ptr(), parameter.detach().to(torch.bfloat16)
                        )
                    copies[key] = cached
                    layer._parameters[name] = cached.copy
                    self._swapped.append((layer, name, parameter))
        self._copies = copies


__all__ = ["CACHED_MODULES", "AutocastWeightCache", "applies"]
