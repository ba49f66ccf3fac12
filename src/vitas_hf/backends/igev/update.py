"""The multi-level ConvGRU update block of IGEV-Stereo."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ...interpolation import resize_bilinear
from .blocks import concatenate_for_convolution


class ConvGRU(nn.Module):
    """
    A 3x3 convolutional GRU whose gates also receive precomputed context biases.

    The update (z) and reset (r) gates read the same input, so they run as one convolution whose weights are `convz`
    and `convr` stacked (`gate_parameters`, taken once per forward pass by the caller); the parameters stay separate,
    in IGEV-Stereo's layout.
    """

    def __init__(self, hidden_dim: int, input_dim: int):
        super().__init__()
        self.convz = nn.Conv2d(hidden_dim + input_dim, hidden_dim, 3, padding=1)
        self.convr = nn.Conv2d(hidden_dim + input_dim, hidden_dim, 3, padding=1)
        self.convq = nn.Conv2d(hidden_dim + input_dim, hidden_dim, 3, padding=1)

    def gate_parameters(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The z and r convolutions as one: weight (2 C_h, C_h + C_in, 3, 3) and bias (2 C_h,), differentiable."""
        return torch.cat((self.convz.weight, self.convr.weight)), torch.cat((self.convz.bias, self.convr.bias))

    def forward(
        self,
        hidden: torch.Tensor,
        context: tuple[torch.Tensor, torch.Tensor],
        gates: tuple[torch.Tensor, torch.Tensor],
        *inputs: torch.Tensor,
    ) -> torch.Tensor:
        """
        Args:
            hidden: (B, C_h, H, W) state.
            context: the z and r biases stacked (B, 2 C_h, H, W), and the q bias (B, C_h, H, W).
            gates: `gate_parameters()`.
            inputs: (B, *, H, W) maps, concatenated to C_in channels.

        Returns:
            The new (B, C_h, H, W) state.
        """
        x = concatenate_for_convolution(inputs, self.convq.weight)
        z, r = self.update_and_reset_gates(hidden, context[0], gates, x)
        q = torch.tanh(self.convq(concatenate_for_convolution((r * hidden, x), self.convq.weight)) + context[1])
        return (1 - z) * hidden + z * q

    def update_and_reset_gates(
        self, hidden: torch.Tensor, context_zr: torch.Tensor, gates: tuple[torch.Tensor, torch.Tensor], x: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The update gate z and the reset gate r, (B, C_h, H, W) each in (0, 1), from the state, the stacked z/r
        context biases, `gate_parameters()` and the concatenated inputs `x` (B, C_in, H, W)."""
        weight, bias = gates
        gate_inputs = F.conv2d(concatenate_for_convolution((hidden, x), weight), weight, bias, padding=1) + context_zr
        z, r = torch.sigmoid(gate_inputs).chunk(2, dim=1)
        return z, r


class BasicMotionEncoder(nn.Module):
    """Encodes the looked-up geometry features and the current disparity into 128 motion channels."""

    def __init__(self, geometry_channels: int):
        super().__init__()
        self.convc1 = nn.Conv2d(geometry_channels, 64, 1)
        self.convc2 = nn.Conv2d(64, 64, 3, padding=1)
        self.convd1 = nn.Conv2d(1, 64, 7, padding=3)
        self.convd2 = nn.Conv2d(64, 64, 3, padding=1)
        self.conv = nn.Conv2d(128, 127, 3, padding=1)

    def forward(self, disparity: torch.Tensor, geometry: torch.Tensor) -> torch.Tensor:
        """disparity (B, 1, H, W), geometry (B, C_geo, H, W) -> (B, 128, H, W)."""
        geometry = F.relu(self.convc2(F.relu(self.convc1(geometry))))
        motion = F.relu(self.convd2(F.relu(self.convd1(disparity))))
        return torch.cat((F.relu(self.conv(torch.cat((geometry, motion), dim=1))), disparity), dim=1)


class DispHead(nn.Module):
    """Two 3x3 convs from the 1/4 hidden state to a disparity update."""

    def __init__(self, input_dim: int, hidden_dim: int = 256):
        super().__init__()
        self.conv1 = nn.Conv2d(input_dim, hidden_dim, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden_dim, 1, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(F.relu(self.conv1(x)))


def pool2x(x: torch.Tensor) -> torch.Tensor:
    return F.avg_pool2d(x, 3, stride=2, padding=1)


def interp(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return resize_bilinear(x, like.shape[2:])


class BasicMultiUpdateBlock(nn.Module):
    """
    ConvGRUs at 1/16, 1/8 and 1/4, only the `num_levels` finest built (coarse first, each fed by its neighbours),
    then the disparity update and the mask features of the convex upsampling from the 1/4 state.

    Args:
        hidden_dims: GRU widths at 1/4, 1/8, 1/16.
        num_levels: GRU levels in use (1 to 3).
        geometry_channels: channels of the geometry lookup.
    """

    def __init__(self, hidden_dims: list[int], num_levels: int, geometry_channels: int):
        super().__init__()
        dim_4, dim_8, dim_16 = hidden_dims
        self.num_levels = num_levels
        self.encoder = BasicMotionEncoder(geometry_channels)
        self.gru04 = ConvGRU(dim_4, 128 + dim_8 * (num_levels > 1))
        if num_levels >= 2:  # the GRUs of the levels not in use are not built: DDP requires every parameter used
            self.gru08 = ConvGRU(dim_8, dim_4 + dim_16 * (num_levels == 3))
        if num_levels == 3:
            self.gru16 = ConvGRU(dim_16, dim_8)
        self.disp_head = DispHead(dim_4, hidden_dim=256)
        self.mask_feat_4 = nn.Sequential(nn.Conv2d(dim_4, 32, 3, padding=1), nn.ReLU())

    def gate_parameters(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The stacked z/r gate parameters of the GRUs in use, 1/4 first (see [`ConvGRU.gate_parameters`])."""
        grus = [getattr(self, f"gru{scale}") for scale in ("04", "08", "16")[: self.num_levels]]
        return [gru.gate_parameters() for gru in grus]

    def forward(
        self,
        hidden: list[torch.Tensor],
        context: list[tuple[torch.Tensor, torch.Tensor]],
        gates: list[tuple[torch.Tensor, torch.Tensor]],
        geometry: torch.Tensor,
        disparity: torch.Tensor,
    ) -> tuple[list[torch.Tensor], torch.Tensor]:
        """
        Args:
            hidden: GRU states, fine to coarse.
            context: per level the stacked (z, r) and the q biases.
            gates: `gate_parameters()`, taken once per forward pass.
            geometry: (B, C_geo, H/4, W/4) looked-up geometry features.
            disparity: (B, 1, H/4, W/4) current disparity.

        Returns:
            The new states and the (B, 1, H/4, W/4) disparity update. The mask features of the upsampling are
            `mask_feat_4(states[0])`, computed only for the iterations that are upsampled.
        """
        hidden = list(hidden)
        if self.num_levels == 3:
            hidden[2] = self.gru16(hidden[2], context[2], gates[2], pool2x(hidden[1]))
        if self.num_levels >= 2:
            coarser = (interp(hidden[2], hidden[1]),) if self.num_levels == 3 else ()
            hidden[1] = self.gru08(hidden[1], context[1], gates[1], pool2x(hidden[0]), *coarser)
        motion = self.encoder(disparity, geometry)
        coarser = (interp(hidden[1], hidden[0]),) if self.num_levels > 1 else ()
        hidden[0] = self.gru04(hidden[0], context[0], gates[0], motion, *coarser)
        return hidden, self.disp_head(hidden[0])
