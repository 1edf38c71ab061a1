"""Building blocks shared by the dynamics model, the policy encoder and the policy decoder."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


class ResidualBlock(nn.Module):
    """``LayerNorm(x + Dropout(SiLU(Linear([x, cond]))))``: the paper's Transformer-style block.

    Args:
        dim: width of ``x`` (and of the output).
        dropout: dropout probability.
        cond_dim: width of an optional extra input joined to ``x`` before the linear layer.

    Examples:
        >>> block = ResidualBlock(8, dropout=0.0)
        >>> block(torch.zeros(3, 8)).shape
        torch.Size([3, 8])
    """

    def __init__(self, dim: int, dropout: float = 0.1, cond_dim: int = 0):
        super().__init__()
        self.linear = nn.Linear(dim + cond_dim, dim)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        inp = x if cond is None else torch.cat([x, cond], dim=-1)
        return self.norm(x + self.dropout(F.silu(self.linear(inp))))


class ResidualMLP(nn.Module):
    """An MLP of ``num_layers`` hidden layers: one input layer, then residual blocks.

    The conditioning input (the policy embedding z) joins after the first layer, as in the paper.
    With ``cond_dim=0`` the network has exactly the same layers and widths apart from z's input
    columns, so PAM and PCM compare like with like.

    Examples:
        >>> mlp = ResidualMLP(5, 2, hidden_size=16, num_layers=4, cond_dim=3)
        >>> mlp(torch.zeros(7, 5), torch.zeros(7, 3)).shape
        torch.Size([7, 2])
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden_size: int = 200,
        num_layers: int = 4,
        dropout: float = 0.1,
        cond_dim: int = 0,
    ):
        super().__init__()
        if num_layers < 2:
            raise ValueError(f"num_layers must be >= 2 (input layer + one block), got {num_layers}")
        self.input_layer = nn.Linear(in_dim, hidden_size)
        self.blocks = nn.ModuleList(
            ResidualBlock(hidden_size, dropout, cond_dim if i == 0 else 0)
            for i in range(num_layers - 1)
        )
        self.output_layer = nn.Linear(hidden_size, out_dim)

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        h = F.silu(self.input_layer(x))
        for i, block in enumerate(self.blocks):
            h = block(h, cond if i == 0 else None)
        return self.output_layer(h)


class SoftClampedLogVar(nn.Module):
    """Log-variance kept between learned bounds by soft clamping (PETS-style).

    ``penalty()`` returns ``sum(max_logvar) - sum(min_logvar)``, which the loss adds (scaled)
    so the bounds tighten around the data instead of drifting apart.

    Examples:
        >>> clamp = SoftClampedLogVar(2)
        >>> out = clamp(torch.tensor([[100.0, -100.0]]))
        >>> bool((out < 0.51).all() and (out > -10.01).all())
        True
    """

    def __init__(self, dim: int, init_max: float = 0.5, init_min: float = -10.0):
        super().__init__()
        self.max_logvar = nn.Parameter(torch.full((dim,), float(init_max)))
        self.min_logvar = nn.Parameter(torch.full((dim,), float(init_min)))

    def forward(self, raw: torch.Tensor) -> torch.Tensor:
        logvar = self.max_logvar - F.softplus(self.max_logvar - raw)
        return self.min_logvar + F.softplus(logvar - self.min_logvar)

    def penalty(self) -> torch.Tensor:
        return self.max_logvar.sum() - self.min_logvar.sum()


class PolicyEncoder(nn.Module):
    """GRU over ``(normalised s_{t-1}, a_{t-1})`` with a residual connection and LayerNorm.

    Hidden states are ``[N, layers, H]`` (TorchRL's layout); the transpose to ``nn.GRU``'s
    ``[layers, N, H]`` happens here and nowhere else.
    """

    def __init__(self, in_dim: int, hidden_size: int, num_layers: int, embedding_size: int):
        super().__init__()
        self.input_layer = nn.Linear(in_dim, hidden_size)
        self.gru = nn.GRU(hidden_size, hidden_size, num_layers, batch_first=True)
        self.norm = nn.LayerNorm(hidden_size)
        self.output_layer = nn.Linear(hidden_size, embedding_size)

    def forward(self, inputs: torch.Tensor, hidden: torch.Tensor):
        """inputs ``[N, T, in_dim]``, hidden ``[N, layers, H]`` -> z ``[N, T, E]``, last hidden ``[N, layers, H]``."""
        e = F.silu(self.input_layer(inputs))
        g, last = self.gru(e, hidden.transpose(0, 1).contiguous())
        return self.output_layer(self.norm(e + g)), last.transpose(0, 1)
