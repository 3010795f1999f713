"""Convolutional LSTM cell (Shi et al. 2015), the recurrent unit of the video models (§4)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

LSTMState = tuple[Tensor, Tensor]  # hidden and cell, each [B,C,h,w]


class ConvLSTMCell(nn.Module):
    """One ConvLSTM layer: gates from a `kernel`x`kernel` convolution of [input, hidden].

    forward(x [B,Cin,h,w], state or None) -> (hidden [B,C,h,w], (hidden, cell)). The hidden state
    is layer-normalised over (C,h,w) before the output gate, which keeps small models stable.

    All four gates go through one sigmoid of the whole gate tensor, tanh written as
    tanh(x) = 2 sigmoid(2x) - 1 (the candidate's kernel rows and bias doubled by `_gate_scale`): in
    channels-last memory a gate's channels are a strided slice, on which sigmoid and tanh run
    ~10x slower than on the contiguous tensor (28% -> 7% of a channels-last CEM step, docs/speed.md).
    """

    def __init__(self, in_channels: int, channels: int, kernel: int = 3):
        super().__init__()
        self.channels = channels
        self.gates = nn.Conv2d(in_channels + channels, 4 * channels, kernel, padding=kernel // 2)
        self.norm = nn.GroupNorm(1, channels)
        with torch.no_grad():  # forget-gate bias 1: remember by default
            self.gates.bias[channels:2 * channels].fill_(1.0)
        scale = torch.ones(1, 4 * channels, 1, 1)
        scale[:, 2 * channels:3 * channels] = 2.0  # the candidate g: tanh(g) = 2 sigmoid(2g) - 1
        self.register_buffer("_gate_scale", scale, persistent=False)

    def initial_state(self, x: Tensor) -> LSTMState:
        zeros = x.new_zeros(x.shape[0], self.channels, *x.shape[-2:])
        return zeros, zeros

    def forward(self, x: Tensor, state: LSTMState | None = None) -> tuple[Tensor, LSTMState]:
        h, c = self.initial_state(x) if state is None else state
        scale = self._gate_scale  # the candidate's rows of the kernel and bias doubled: no pass over the gates
        z = F.conv2d(torch.cat([x, h], dim=1), self.gates.weight * scale.view(-1, 1, 1, 1),
                     self.gates.bias * scale.view(-1), padding=self.gates.padding)
        i, f, g2, o = torch.sigmoid(z).chunk(4, dim=1)
        c = f * c + i * (2 * g2 - 1)
        norm = self.norm  # 2 * GroupNorm(c) through doubled affine parameters
        h = o * (2 * torch.sigmoid(F.group_norm(c, norm.num_groups, 2 * norm.weight, 2 * norm.bias, norm.eps)) - 1)
        return h, (h, c)
