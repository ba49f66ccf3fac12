"""GMStereo's disparity propagation: self-attention over the left features carries disparity from confident pixels
to their look-alikes."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class SelfAttnPropagation(nn.Module):
    """
    Self-attention with the left features as queries and keys and the disparity as values, over the whole image
    (`radius <= 0`) or over a `(2 radius + 1)^2` window (zero-padded: beyond the border a key of zeros, a value of 0).

    As in GMStereo, the global form projects the keys from the projected queries (`k_proj(q_proj(x))`), the local
    form from the features (`k_proj(x)`); the released weights were trained so.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.q_proj = nn.Linear(channels, channels)
        self.k_proj = nn.Linear(channels, channels)

    def forward(self, features: torch.Tensor, disparity: torch.Tensor, radius: int) -> torch.Tensor:
        """features (B, C, H, W), disparity (B, 1, H, W) -> the propagated (B, 1, H, W) disparity, float32."""
        batch, channels, height, width = features.shape
        tokens = features.flatten(2).transpose(1, 2)  # (B, HW, C)
        query = self.q_proj(tokens).float()
        value = disparity.float()
        if radius <= 0:
            key = self.k_proj(self.q_proj(tokens)).float()
            probabilities = F.softmax(query @ key.transpose(1, 2) / channels**0.5, dim=-1)  # (B, HW, HW)
            return (probabilities @ value.flatten(2).transpose(1, 2)).transpose(1, 2).reshape(batch, 1, height, width)
        size = (2 * radius + 1) ** 2
        key = self.k_proj(tokens).float().transpose(1, 2).reshape(batch, channels, height, width)
        key_windows = F.unfold(key, 2 * radius + 1, padding=radius).view(batch, channels, size, height * width)
        value_windows = F.unfold(value, 2 * radius + 1, padding=radius).view(batch, size, height * width)
        scores = torch.einsum("bnc,bckn->bnk", query, key_windows) / channels**0.5
        probabilities = F.softmax(scores, dim=-1)  # (B, HW, K)
        return (probabilities * value_windows.transpose(1, 2)).sum(-1).view(batch, 1, height, width)
