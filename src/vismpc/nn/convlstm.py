"""Convolutional LSTM cell (Shi et al. 2015), the recurrent unit of the video models (§4)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

LSTMState = tuple[Tensor, Tensor]  # hidden and cell, each [B,C,h,w]


class ConvLSTMCell(nn.Module):
    """One ConvLSTM layer: gates from a `kernel`x`kernel` convolution of [input, hidden].

    forward(x [B,Cin,h,w], state or None) -> (hidden [B,C,h,w], (hidden, cell)). The hidden state
    is layer-normalised over (C,h,w) before the output gate, which keeps small models stable.
    """

    def __init__(self, in_channels: int, channels: int, kernel: int = 3):
        super().__init__()
        self.channels = channels
        self.gates = nn.Conv2d(in_channels + channels, 4 * channels, kernel, padding=kernel // 2)
        self.norm = nn.GroupNorm(1, channels)
        with torch.no_grad():  # forget-gate bias 1: remember by default
            self.gates.bias[channels:2 * channels].fill_(1.0)

    def initial_state(self, x: Tensor) -> LSTMState:
        zeros = x.new_zeros(x.shape[0], self.channels, *x.shape[-2:])
        return zeros, zeros

    def forward(self, x: Tensor, state: LSTMState | None = None) -> tuple[Tensor, LSTMState]:
        h, c = self.initial_state(x) if state is None else state
        i, f, g, o = self.gates(torch.cat([x, h], dim=1)).chunk(4, dim=1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(self.norm(c))
        return h, (h, c)
