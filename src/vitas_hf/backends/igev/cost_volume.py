"""Cost volumes of IGEV-Stereo: the group-wise correlation volume, its hourglass regulariser, and the combined
geometry encoding volume sampled by the GRU iterations."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ... import hardware
from ..sampling import linear_sample
from .blocks import BasicConv, FeatureAtt


def groupwise_correlation_volume(
    left: torch.Tensor, right: torch.Tensor, max_disparity: int, groups: int
) -> torch.Tensor:
    """
    Group-wise correlation: `volume[b, g, d, y, x] = mean_c(left[b, g, c, y, x] * right[b, g, c, y, x - d])`, zero where
    `x - d` leaves the image.

    Args:
        left, right: (B, C, H, W) matching features.
        max_disparity: number of disparities D (at this scale).
        groups: number of channel groups G.

    Returns:
        (B, G, D, H, W).
    """
    batch, channels, height, width = left.shape  # groups divide channels: checked by ViTAStereoConfig
    per_group = channels // groups
    left = left.reshape(batch, groups, per_group, height, width)
    # one product per disparity against the right map shifted by d, zeros shifted in from the left border: a few
    # large elementwise passes that stream through memory, where one product over every disparity window at once
    # is a strided reduction nearly three times slower on CPU, with a temporary per_group times the volume
    padded = F.pad(right, (max_disparity - 1, 0)).reshape(batch, groups, per_group, height, width + max_disparity - 1)
    return torch.stack(
        [
            (left * padded[..., max_disparity - 1 - d : max_disparity - 1 - d + width]).mean(2)
            for d in range(max_disparity)
        ],
        dim=2,
    )


def all_pairs_row_correlation(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """
    (B, C, H, W1) x (B, C, H, W2) -> (B, H, W1, W2): the unscaled dot product of every left pixel with every right
    pixel of its row. Computed in float32 where the compute dtype is float16, whose range the sum over channels can
    exceed (bfloat16 has float32's range, and float32's speed would be lost).
    """
    if hardware.compute_dtype(left) != torch.float16:
        return torch.einsum("bchx,bchy->bhxy", left, right)
    with hardware.autocast_off(left):
        return torch.einsum("bchx,bchy->bhxy", left.float(), right.float())


def disparity_regression(probabilities: torch.Tensor) -> torch.Tensor:
    """Soft-argmin: (B, D, H, W) probabilities over disparities 0..D-1 -> (B, 1, H, W) expected disparity."""
    disparities = torch.arange(probabilities.shape[1], dtype=probabilities.dtype, device=probabilities.device)
    return (probabilities * disparities.view(1, -1, 1, 1)).sum(1, keepdim=True)


def context_upsample(disparity: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """
    Convex upsampling by 4: each full-resolution pixel is a weighted mean of the 3x3 low-resolution neighbourhood.

    Args:
        disparity: (B, 1, h, w), already in full-resolution pixels.
        weights: (B, 9, 4h, 4w), softmax-normalised over the 9 neighbours.

    Returns:
        (B, 4h, 4w).
    """
    batch, _, height, width = disparity.shape
    neighbours = F.unfold(disparity, 3, padding=1).reshape(batch, 9, height, width)
    neighbours = neighbours.repeat_interleave(4, dim=2).repeat_interleave(4, dim=3)
    return (neighbours * weights).sum(1)


def _conv3d(in_channels: int, out_channels: int, stride: int = 1, kernel_size: int = 3) -> BasicConv:
    return BasicConv(
        in_channels, out_channels, is_3d=True, kernel_size=kernel_size, stride=stride, padding=kernel_size // 2
    )


def _deconv3d(in_channels: int, out_channels: int, norm: bool = True, relu: bool = True) -> BasicConv:
    return BasicConv(
        in_channels, out_channels, deconv=True, is_3d=True, norm=norm, relu=relu, kernel_size=4, stride=2, padding=1
    )


class Hourglass(nn.Module):
    """
    The 3D hourglass that turns the group-wise correlation volume into the geometry encoding volume; the excitation
    gates take the adapter's 1/8, 1/16 and 1/32 left features.

    Args:
        channels: width of the input volume (8 in IGEV-Stereo).
        feature_channels: widths of the left features at 1/8, 1/16, 1/32.
    """

    def __init__(self, channels: int, feature_channels: list[int]):
        super().__init__()
        c, (f8, f16, f32) = channels, feature_channels
        self.conv1 = nn.Sequential(_conv3d(c, 2 * c, stride=2), _conv3d(2 * c, 2 * c))
        self.conv2 = nn.Sequential(_conv3d(2 * c, 4 * c, stride=2), _conv3d(4 * c, 4 * c))
        self.conv3 = nn.Sequential(_conv3d(4 * c, 6 * c, stride=2), _conv3d(6 * c, 6 * c))
        self.conv3_up = _deconv3d(6 * c, 4 * c)
        self.conv2_up = _deconv3d(4 * c, 2 * c)
        self.conv1_up = _deconv3d(2 * c, 8, norm=False, relu=False)
        self.agg_0 = nn.Sequential(_conv3d(8 * c, 4 * c, kernel_size=1), _conv3d(4 * c, 4 * c), _conv3d(4 * c, 4 * c))
        self.agg_1 = nn.Sequential(_conv3d(4 * c, 2 * c, kernel_size=1), _conv3d(2 * c, 2 * c), _conv3d(2 * c, 2 * c))
        self.feature_att_8 = FeatureAtt(2 * c, f8)
        self.feature_att_16 = FeatureAtt(4 * c, f16)
        self.feature_att_32 = FeatureAtt(6 * c, f32)
        self.feature_att_up_16 = FeatureAtt(4 * c, f16)
        self.feature_att_up_8 = FeatureAtt(2 * c, f8)

    def forward(self, volume: torch.Tensor, features: list[torch.Tensor]) -> torch.Tensor:
        """volume (B, C, D, H, W) at 1/4, features = left pyramid (1/4 .. 1/32) -> (B, 8, D, H, W)."""
        conv1 = self.feature_att_8(self.conv1(volume), features[1])
        conv2 = self.feature_att_16(self.conv2(conv1), features[2])
        conv3 = self.feature_att_32(self.conv3(conv2), features[3])
        conv2 = self.agg_0(torch.cat((self.conv3_up(conv3), conv2), dim=1))
        conv2 = self.feature_att_up_16(conv2, features[2])
        conv1 = self.agg_1(torch.cat((self.conv2_up(conv2), conv1), dim=1))
        conv1 = self.feature_att_up_8(conv1, features[1])
        return self.conv1_up(conv1)


class CombinedGeoEncodingVolume:
    """
    The geometry encoding of IGEV-Stereo, looked up at every GRU iteration: the regularised geometry volume and an
    all-pairs row correlation of the matching features, each as a pyramid pooled along disparity, sampled at
    `2 r + 1` points around the current disparity.

    Args:
        left, right: (B, C, H, W) matching features at 1/4.
        geometry_volume: (B, C_g, D, H, W) geometry encoding volume.
        num_levels: pyramid levels.
        radius: lookup radius r.
    """

    def __init__(
        self, left: torch.Tensor, right: torch.Tensor, geometry_volume: torch.Tensor, num_levels: int, radius: int
    ):
        batch, volume_channels, disparities, height, width = geometry_volume.shape
        self.radius = radius
        self.shape = (batch, height, width)
        correlation = all_pairs_row_correlation(left, right).reshape(batch * height * width, 1, width)
        volume = geometry_volume.permute(0, 3, 4, 1, 2).reshape(batch * height * width, volume_channels, disparities)
        self.volume_pyramid = [volume]
        self.correlation_pyramid = [correlation]
        for _ in range(num_levels - 1):
            self.volume_pyramid.append(F.avg_pool1d(self.volume_pyramid[-1], 2, stride=2))
            self.correlation_pyramid.append(F.avg_pool1d(self.correlation_pyramid[-1], 2, stride=2))

    def __call__(self, disparity: torch.Tensor, columns: torch.Tensor) -> torch.Tensor:
        """
        Args:
            disparity: (B, 1, H, W) current disparity at 1/4 scale.
            columns: (B*H*W, 1) x coordinate of every pixel.

        Returns:
            (B, num_levels * (2 r + 1) * (C_g + 1), H, W) geometry features, channels-last in memory (as they are
            gathered): the caller lays them out for the convolution that reads them.
        """
        batch, height, width = self.shape
        offsets = torch.arange(-self.radius, self.radius + 1, device=disparity.device, dtype=torch.float32)
        disparity = disparity.float().reshape(-1, 1)
        features = []
        for level, (volume, correlation) in enumerate(zip(self.volume_pyramid, self.correlation_pyramid, strict=True)):
            scale = 2**level
            features.append(linear_sample(volume, disparity / scale + offsets).flatten(1))
            features.append(linear_sample(correlation, columns / scale - disparity / scale + offsets).flatten(1))
        return torch.cat(features, dim=1).view(batch, height, width, -1).permute(0, 3, 1, 2)

    def volume_channels(self, volume_channels: int) -> torch.Tensor:
        """(C,) bool over the channels [`__call__`] returns: True where they sample the geometry volume (of
        `volume_channels` channels), False where they sample the all-pairs correlation."""
        window = 2 * self.radius + 1
        level = [True] * (volume_channels * window) + [False] * window
        return torch.tensor(level * len(self.volume_pyramid))

    def select(self, rows: torch.Tensor) -> None:
        """Keeps only the pairs that `rows` (B,) bool marks (the finished pairs of an adaptive stop leave)."""
        batch, height, width = self.shape
        rows = rows.to(self.volume_pyramid[0].device)

        def pick(pyramid: list[torch.Tensor]) -> list[torch.Tensor]:
            return [level.view(batch, height * width, *level.shape[1:])[rows].flatten(0, 1) for level in pyramid]

        self.volume_pyramid, self.correlation_pyramid = pick(self.volume_pyramid), pick(self.correlation_pyramid)
        self.shape = (int(rows.sum()), height, width)
