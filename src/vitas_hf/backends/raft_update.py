"""RAFT's update block as GMStereo's regression refinement and CREStereo's recurrent update use it: motion encoding,
a separable ConvGRU step, the update head and the convex-upsampling mask (module names follow theirs, so their
weights map one to one)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

HIDDEN_CHANNELS = 128  # GRU state and context widths
MOTION_CHANNELS = 128


class FlowHead(nn.Module):
    """Two 3x3 convs from the GRU state to a disparity (1 channel) or flow (2 channels) update."""

    def __init__(self, input_dim: int = HIDDEN_CHANNELS, hidden_dim: int = 256, flow_channels: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(input_dim, hidden_dim, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden_dim, flow_channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(F.relu(self.conv1(x)))


class SepConvGRU(nn.Module):
    """A ConvGRU step with 1x5 convolutions, then another with 5x1 convolutions."""

    def __init__(self, hidden_dim: int, input_dim: int, kernel_size: int = 5):
        super().__init__()
        padding = kernel_size // 2
        for suffix, kernel, pad in (("1", (1, kernel_size), (0, padding)), ("2", (kernel_size, 1), (padding, 0))):
            for gate in ("z", "r", "q"):
                conv = nn.Conv2d(hidden_dim + input_dim, hidden_dim, kernel, padding=pad)
                self.add_module(f"conv{gate}{suffix}", conv)

    def forward(self, hidden: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """hidden (B, C_h, H, W), x (B, C_x, H, W) -> the new hidden state."""
        for suffix in ("1", "2"):
            hx = torch.cat((hidden, x), dim=1)
            z = torch.sigmoid(getattr(self, f"convz{suffix}")(hx))
            r = torch.sigmoid(getattr(self, f"convr{suffix}")(hx))
            q = torch.tanh(getattr(self, f"convq{suffix}")(torch.cat((r * hidden, x), dim=1)))
            hidden = (1 - z) * hidden + z * q
        return hidden


class BasicMotionEncoder(nn.Module):
    """Encodes the local correlation and the current disparity (or flow) into `MOTION_CHANNELS` channels (the last
    ones are the disparity itself)."""

    def __init__(self, correlation_channels: int, flow_channels: int = 1):
        super().__init__()
        self.convc1 = nn.Conv2d(correlation_channels, 256, 1)
        self.convc2 = nn.Conv2d(256, 192, 3, padding=1)
        self.convf1 = nn.Conv2d(flow_channels, 128, 7, padding=3)
        self.convf2 = nn.Conv2d(128, 64, 3, padding=1)
        self.conv = nn.Conv2d(64 + 192, MOTION_CHANNELS - flow_channels, 3, padding=1)

    def forward(self, disparity: torch.Tensor, correlation: torch.Tensor) -> torch.Tensor:
        """disparity (B, F, H, W), correlation (B, C_corr, H, W) -> (B, MOTION_CHANNELS, H, W)."""
        correlation = F.relu(self.convc2(F.relu(self.convc1(correlation))))
        motion = F.relu(self.convf2(F.relu(self.convf1(disparity))))
        return torch.cat((F.relu(self.conv(torch.cat((correlation, motion), dim=1))), disparity), dim=1)


class BasicUpdateBlock(nn.Module):
    """
    One refinement step: motion encoding, the separable GRU, the update and the convex-upsampling mask.

    Args:
        correlation_channels: channels of the correlation looked up.
        upsample_factor: factor of the convex upsampling the mask drives.
        flow_channels: 1 (disparity, GMStereo) or 2 (a 2D flow, CREStereo).
        mask_scale: factor on the mask logits (CREStereo: 0.25, "to balance gradients").
    """

    def __init__(self, correlation_channels: int, upsample_factor: int, flow_channels: int = 1, mask_scale: float = 1):
        super().__init__()
        self.mask_scale = mask_scale
        self.encoder = BasicMotionEncoder(correlation_channels, flow_channels)
        self.gru = SepConvGRU(HIDDEN_CHANNELS, HIDDEN_CHANNELS + MOTION_CHANNELS)
        self.flow_head = FlowHead(HIDDEN_CHANNELS, hidden_dim=256, flow_channels=flow_channels)
        self.mask = nn.Sequential(
            nn.Conv2d(HIDDEN_CHANNELS, 256, 3, padding=1), nn.ReLU(), nn.Conv2d(256, upsample_factor**2 * 9, 1)
        )

    def forward(
        self, hidden: torch.Tensor, context: torch.Tensor, correlation: torch.Tensor, disparity: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """
        Args:
            hidden, context: (B, 128, H, W).
            correlation: (B, C_corr, H, W).
            disparity: (B, F, H, W) disparity or flow.

        Returns:
            The new state, the (B, 9 * factor^2, H, W) upsampling mask logits and the (B, F, H, W) update.
        """
        motion = self.encoder(disparity, correlation)
        hidden = self.gru(hidden, torch.cat((context, motion), dim=1))
        mask = self.mask(hidden)
        return hidden, mask * self.mask_scale if self.mask_scale != 1 else mask, self.flow_head(hidden)


def convex_upsample(flow: torch.Tensor, mask: torch.Tensor, factor: int) -> torch.Tensor:
    """
    RAFT's convex upsampling: each of the `factor x factor` sub-pixels of a low-resolution pixel is a softmax-weighted
    mean of its 3x3 neighbourhood (zeros beyond the border), values scaled by `factor`.

    Args:
        flow: (B, F, h, w) disparity or flow in pixels of this scale.
        mask: (B, 9 * factor^2, h, w) logits, ordered (neighbour, sub-row, sub-column).
        factor: upsampling factor.

    Returns:
        (B, F, factor * h, factor * w) in pixels of the upsampled scale, float32.
    """
    batch, channels, height, width = flow.shape
    weights = F.softmax(mask.float().view(batch, 1, 9, factor, factor, height, width), dim=2)
    neighbours = F.unfold(factor * flow.float(), 3, padding=1).view(batch, channels, 9, 1, 1, height, width)
    upsampled = (weights * neighbours).sum(2)  # (B, F, factor, factor, h, w)
    return upsampled.permute(0, 1, 4, 2, 5, 3).reshape(batch, channels, factor * height, factor * width)


def convex_upsample_bytes(pixels: int, factor: int, flow_channels: int) -> int:
    """Bytes [`convex_upsample`] allocates for `pixels` low-resolution pixels (batch included): the float32 softmax
    weights, the gathered neighbours, their weighted products and the upsampled flow."""
    weights = 9 * factor**2 * pixels
    return 4 * (weights * (1 + flow_channels) + flow_channels * pixels * (9 + factor**2))


def update_step_bytes(pixels: int, factor: int, flow_channels: int, element_size: int) -> int:
    """Bytes one [`BasicUpdateBlock`] step and the convex upsampling of its output hold at `pixels` pixels (batch
    included): state and context, the motion encoder's maps, the GRU's inputs and gates, the mask logits."""
    encoder = 256 + 192 + 128 + 64 + MOTION_CHANNELS
    gru = 2 * (2 * HIDDEN_CHANNELS + MOTION_CHANNELS) + 3 * HIDDEN_CHANNELS
    heads = 2 * 256 + 9 * factor**2
    maps = (2 * HIDDEN_CHANNELS + encoder + gru + heads) * pixels * element_size
    return maps + convex_upsample_bytes(pixels, factor, flow_channels)
