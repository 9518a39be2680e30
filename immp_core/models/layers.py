"""Building blocks shared by the backbones: masked history encoding, masked attention, kinematics.

Masks follow `Batch`: True where a point exists. Absent points are never read: every
encoder input is zeroed where its mask is False, so whatever an absent slot holds
cannot reach a model's output.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def step_features(points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(..., T, 2) points -> (..., T, 5): position, step displacement, validity.

    A displacement exists only where the step and the one before are both present, so
    a gap (or the first present step) contributes no fake velocity.
    """
    valid = mask.to(points.dtype).unsqueeze(-1)
    positions = points * valid
    pair = (mask[..., 1:] & mask[..., :-1]).to(points.dtype).unsqueeze(-1)
    delta = (positions[..., 1:, :] - positions[..., :-1, :]) * pair
    delta = torch.cat([torch.zeros_like(delta[..., :1, :]), delta], dim=-2)
    return torch.cat([positions, delta, valid], dim=-1)


def final_hidden(lstm: nn.LSTM, features: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """(..., T, F) sequences -> (..., hidden) final LSTM states, computed for `rows` only.

    Rows that are False (padded neighbours) are never fed to the LSTM and come out as
    zeros: padding costs no compute, and whatever reads these rows must mask them anyway.
    """
    lead, steps = features.shape[:-2], features.shape[-2]
    flat = features.reshape(-1, steps, features.shape[-1])
    keep = rows.reshape(-1).nonzero().squeeze(-1)
    out = features.new_zeros(flat.shape[0], lstm.hidden_size)
    if len(keep):
        _, (hidden, _) = lstm(flat.index_select(0, keep))
        out = out.index_copy(0, keep, hidden[-1])
    return out.reshape(*lead, lstm.hidden_size)


class MaskedHistoryEncoder(nn.Module):
    """An LSTM over every step of a history with absent steps masked out; final hidden state.

    The LSTM always runs over all T steps, oldest first, so the last observed step is
    the last one it reads whatever the number of absent steps before it (no packing,
    which would keep the wrong end when padding sits at the front). Histories with no
    present point encode to zeros.
    """

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.lstm = nn.LSTM(5, hidden, batch_first=True)

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(..., T, 2) points and (..., T) mask -> (..., hidden)."""
        return final_hidden(self.lstm, step_features(points, mask), mask.any(-1))


def masked_softmax(scores: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Softmax over the last axis restricted to `mask`; a row with nothing valid gives zeros.

    Masked scores are set to the most negative float (not -inf) so an all-masked row
    stays finite; multiplying by the mask then zeroes it instead of spreading weight
    uniformly over padding.
    """
    filled = scores.masked_fill(~mask, torch.finfo(scores.dtype).min)
    return torch.softmax(filled, dim=-1) * mask.to(scores.dtype)


class MaskedAttention(nn.Module):
    """Single-head scaled dot-product attention whose keys can be masked out."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.query = nn.Linear(dim, dim)
        self.key = nn.Linear(dim, dim)
        self.value = nn.Linear(dim, dim)
        self.scale = dim**-0.5

    def forward(
        self, queries: torch.Tensor, keys: torch.Tensor, key_mask: torch.Tensor
    ) -> torch.Tensor:
        """(B, Q, D) queries, (B, N, D) keys/values, (B, N) mask -> (B, Q, D) context."""
        scores = self.query(queries) @ self.key(keys).transpose(-1, -2) * self.scale
        weights = masked_softmax(scores, key_mask.unsqueeze(-2))
        return weights @ self.value(keys)


def interaction_transformer(
    hidden: int, heads: int, feedforward: int, layers: int
) -> nn.TransformerEncoder:
    """A pre-norm Transformer encoder over [ego, agents] tokens, without dropout."""
    layer = nn.TransformerEncoderLayer(
        hidden, heads, feedforward, dropout=0.0, batch_first=True, norm_first=True
    )
    # Nested tensors are a fast path for inference only; leaving them off keeps
    # training and evaluation on the same code path.
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


def encode_interaction(
    transformer: nn.TransformerEncoder,
    ego: torch.Tensor,
    agents: torch.Tensor,
    neighbor_mask: torch.Tensor,
) -> torch.Tensor:
    """(B, H) ego and (B, K, H) agent embeddings -> (B, 1 + K, H) tokens, ego first.

    Padded agents are masked out as keys. The ego token is always attended, so no query
    ever faces an empty key set, even with zero real neighbours.
    """
    tokens = torch.cat([ego.unsqueeze(1), agents], dim=1)
    padding = torch.cat([torch.zeros_like(neighbor_mask[:, :1]), ~neighbor_mask], dim=1)
    return transformer(tokens, src_key_padding_mask=padding)


def linear_of_concat(layer: nn.Linear, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """`layer(torch.cat([first, second], -1))` for parts that broadcast against each other,
    without building the broadcast concatenation.

    Each part is multiplied by its own columns of the weight at its own shape, and the two
    products are broadcast-added: when one part is shared along an axis (a scene's token
    beside each of its candidates), its product is taken once instead of once per
    candidate. The same map up to float summation order.
    """
    width = first.shape[-1]
    return F.linear(first, layer.weight[:, :width], layer.bias) + F.linear(
        second, layer.weight[:, width:]
    )


def mlp_of_concat(mlp: nn.Sequential, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """`mlp(torch.cat([first, second], -1))`, its first layer by `linear_of_concat`."""
    first_layer = mlp[0]
    assert isinstance(first_layer, nn.Linear)
    return mlp[1:](linear_of_concat(first_layer, first, second))


def zero_linear(inputs: int, outputs: int) -> nn.Linear:
    """A linear layer starting at zero: a residual head whose initial output is "no change"."""
    layer = nn.Linear(inputs, outputs)
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


def last_present(points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Index (...,) and position (..., 2) of the last present step; index -1 and 0 if none."""
    steps = torch.arange(points.shape[-2], device=points.device)
    index = torch.where(mask, steps, -1).amax(dim=-1)
    gathered = points.gather(-2, index.clamp_min(0)[..., None, None].expand(*index.shape, 1, 2))
    return index, gathered.squeeze(-2) * (index >= 0).unsqueeze(-1).to(points.dtype)


def last_velocity(
    points: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Last present step's index (...,), position (..., 2) and per-step velocity (..., 2).

    The velocity comes from the last two present points, divided by the number of
    steps between them (so a gap does not inflate it); fewer than two present points
    give velocity 0.
    """
    last_index, last_point = last_present(points, mask)
    before = mask & (torch.arange(points.shape[-2], device=points.device) < last_index[..., None])
    prev_index, prev_point = last_present(points, before)
    gap = (last_index - prev_index).clamp_min(1).unsqueeze(-1).to(points.dtype)
    velocity = torch.where((prev_index >= 0).unsqueeze(-1), (last_point - prev_point) / gap, 0.0)
    return last_index, last_point, velocity


def constant_velocity(points: torch.Tensor, mask: torch.Tensor, horizon: int) -> torch.Tensor:
    """(..., T, 2) observed history -> (..., horizon, 2) extrapolated at constant velocity.

    The extrapolation runs on from the last present point (at `last_velocity`) to the
    future steps 1..horizon after the history's last step. One present point: stay
    there. None: zeros.
    """
    last_index, last_point, velocity = last_velocity(points, mask)
    ahead = torch.arange(1, horizon + 1, device=points.device, dtype=points.dtype)
    # Steps from the last present point to each future step (more than k if it went missing).
    final = points.shape[-2] - 1
    elapsed = ahead + (final - last_index.clamp_min(0)).unsqueeze(-1).to(points.dtype)
    return last_point.unsqueeze(-2) + elapsed.unsqueeze(-1) * velocity.unsqueeze(-2)
