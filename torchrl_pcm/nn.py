"""Building blocks shared by the dynamics model, the policy encoder and the policy decoder.

Every layer holds the weights of ``ensemble_size`` members stacked on a leading dimension and
maps ``[K, M, ...]`` inputs to ``[K, M, ...]`` outputs, member ``k`` using its own weights: an
ensemble trains and rolls out in one batched call instead of a Python loop over models. With
``K = 1`` each layer calls the same kernel as its ``torch.nn`` counterpart (``F.linear``,
``F.layer_norm``, ``torch.gru``) and draws its initial weights in the same order, so a single
model is the one ``nn.Linear``/``nn.GRU`` would have built.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F


def _per_member(param: torch.Tensor, ndim: int) -> torch.Tensor:
    """``[K, d]`` viewed as ``[K, 1, ..., 1, d]`` to broadcast against a ``[K, ..., d]`` input."""
    return param.reshape(param.shape[0], *([1] * (ndim - 2)), param.shape[-1])


class EnsembleLinear(nn.Module):
    """``nn.Linear`` for ``K`` members: weight ``[K, out, in]``, bias ``[K, out]``.

    Examples:
        >>> layer = EnsembleLinear(4, 2, ensemble_size=3)
        >>> x = torch.randn(3, 5, 4)
        >>> torch.allclose(layer(x)[1], x[1] @ layer.weight[1].T + layer.bias[1])
        True
    """

    def __init__(self, in_features: int, out_features: int, ensemble_size: int = 1):
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        self.weight = nn.Parameter(torch.empty(ensemble_size, out_features, in_features))
        self.bias = nn.Parameter(torch.empty(ensemble_size, out_features))
        # nn.Linear's initialisation, call for call (its float bounds included), member by member
        for member in self.weight:
            nn.init.kaiming_uniform_(member, a=math.sqrt(5))
        bound = 1.0 / math.sqrt(in_features) if in_features else 0.0
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.weight.shape[0] == 1:
            return F.linear(x, self.weight[0], self.bias[0])
        flat = x.reshape(x.shape[0], -1, x.shape[-1])
        # bmm then add: baddbmm's backward through a broadcast bias is ~20% slower on CPU
        out = torch.bmm(flat, self.weight.transpose(1, 2)) + self.bias.unsqueeze(1)
        return out.reshape(*x.shape[:-1], self.out_features)


class EnsembleLayerNorm(nn.Module):
    """``nn.LayerNorm`` over the last dimension with a per-member affine ``[K, dim]``."""

    def __init__(self, dim: int, ensemble_size: int = 1):
        super().__init__()
        self.dim = dim
        self.weight = nn.Parameter(torch.ones(ensemble_size, dim))
        self.bias = nn.Parameter(torch.zeros(ensemble_size, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.weight.shape[0] == 1:
            return F.layer_norm(x, (self.dim,), self.weight[0], self.bias[0])
        return torch.addcmul(_per_member(self.bias, x.ndim), F.layer_norm(x, (self.dim,)),
                             _per_member(self.weight, x.ndim))


class ResidualBlock(nn.Module):
    """``LayerNorm(x + Dropout(SiLU(Linear([x, cond]))))``: the paper's Transformer-style block.

    Args:
        dim: width of ``x`` (and of the output).
        dropout: dropout probability.
        cond_dim: width of an optional extra input joined to ``x`` before the linear layer.
        ensemble_size: number of members (inputs ``[K, ..., dim]``).

    Examples:
        >>> block = ResidualBlock(8, dropout=0.0)
        >>> block(torch.zeros(1, 3, 8)).shape
        torch.Size([1, 3, 8])
    """

    def __init__(self, dim: int, dropout: float = 0.1, cond_dim: int = 0, ensemble_size: int = 1):
        super().__init__()
        self.linear = EnsembleLinear(dim + cond_dim, dim, ensemble_size)
        self.dropout = nn.Dropout(dropout)
        self.norm = EnsembleLayerNorm(dim, ensemble_size)

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        inp = x if cond is None else torch.cat([x, cond], dim=-1)
        return self.norm(x + self.dropout(F.silu(self.linear(inp))))


class ResidualMLP(nn.Module):
    """An MLP of ``num_layers`` hidden layers: one input layer, then residual blocks.

    The conditioning input (the policy embedding z) joins after the first layer, as in the paper.
    With ``cond_dim=0`` the network has exactly the same layers and widths apart from z's input
    columns, so PAM and PCM compare like with like.

    Examples:
        >>> mlp = ResidualMLP(5, 2, hidden_size=16, num_layers=4, cond_dim=3, ensemble_size=2)
        >>> mlp(torch.zeros(2, 7, 5), torch.zeros(2, 7, 3)).shape
        torch.Size([2, 7, 2])
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden_size: int = 200,
        num_layers: int = 4,
        dropout: float = 0.1,
        cond_dim: int = 0,
        ensemble_size: int = 1,
    ):
        super().__init__()
        if num_layers < 2:
            raise ValueError(f"num_layers must be >= 2 (input layer + one block), got {num_layers}")
        self.input_layer = EnsembleLinear(in_dim, hidden_size, ensemble_size)
        self.blocks = nn.ModuleList(
            ResidualBlock(hidden_size, dropout, cond_dim if i == 0 else 0, ensemble_size)
            for i in range(num_layers - 1)
        )
        self.output_layer = EnsembleLinear(hidden_size, out_dim, ensemble_size)

    @torch.no_grad()
    def absorb_condition(self, cond: torch.Tensor) -> None:
        """Fold a constant conditioning input ``cond`` ``[K, cond_dim]`` into the first block's bias
        and zero its weights: the output for ``cond`` is unchanged and no longer depends on it.

        Examples:
            >>> mlp = ResidualMLP(5, 2, hidden_size=16, cond_dim=3, dropout=0.0)
            >>> x, c = torch.randn(4, 5), torch.randn(1, 3)
            >>> before = mlp(x, c.expand(4, 3))
            >>> mlp.absorb_condition(c)
            >>> torch.allclose(mlp(x, torch.randn(4, 3)), before, atol=1e-6)
            True
        """
        layer = self.blocks[0].linear
        weight = layer.weight[..., layer.in_features - cond.shape[-1]:]  # [K, out, cond_dim], a view
        layer.bias += torch.einsum("koc,kc->ko", weight, cond.to(weight))
        weight.zero_()

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        h = F.silu(self.input_layer(x))
        for i, block in enumerate(self.blocks):
            h = block(h, cond if i == 0 else None)
        return self.output_layer(h)


class SoftClampedLogVar(nn.Module):
    """Log-variance kept between learned per-member bounds ``[K, dim]`` by soft clamping (PETS-style).

    ``penalty()`` returns ``sum(max_logvar) - sum(min_logvar)`` over all members, which the loss
    adds (scaled) so the bounds tighten around the data instead of drifting apart.

    Examples:
        >>> clamp = SoftClampedLogVar(2)
        >>> out = clamp(torch.tensor([[[100.0, -100.0]]]))
        >>> bool((out < 0.51).all() and (out > -10.01).all())
        True
    """

    def __init__(self, dim: int, init_max: float = 0.5, init_min: float = -10.0, ensemble_size: int = 1):
        super().__init__()
        self.max_logvar = nn.Parameter(torch.full((ensemble_size, dim), float(init_max)))
        self.min_logvar = nn.Parameter(torch.full((ensemble_size, dim), float(init_min)))

    def forward(self, raw: torch.Tensor) -> torch.Tensor:
        high, low = _per_member(self.max_logvar, raw.ndim), _per_member(self.min_logvar, raw.ndim)
        logvar = high - F.softplus(high - raw)
        return low + F.softplus(logvar - low)

    def penalty(self) -> torch.Tensor:
        return self.max_logvar.sum() - self.min_logvar.sum()


class EnsembleGRU(nn.Module):
    """A multi-layer GRU for ``K`` members, with ``nn.GRU``'s parameter names plus a member dim.

    ``weight_ih_l{i}`` ``[K, 3H, in]``, ``weight_hh_l{i}`` ``[K, 3H, H]``, ``bias_ih_l{i}`` /
    ``bias_hh_l{i}`` ``[K, 3H]`` (gates r, z, n, as ``nn.GRU``). ``K = 1`` runs PyTorch's fused
    ``torch.gru``; ``K > 1`` runs the same equations batched over members: each layer's input
    projection for all steps is one ``baddbmm``, then one ``baddbmm`` per step for the recurrence
    (``torch.func.vmap`` has no batching rule for ``aten::gru``). The test suite checks the two
    agree.

    Examples:
        >>> gru = EnsembleGRU(4, 6, num_layers=2, ensemble_size=3)
        >>> out, last = gru(torch.randn(3, 5, 7, 4), torch.zeros(3, 5, 2, 6))
        >>> out.shape, last.shape
        (torch.Size([3, 5, 7, 6]), torch.Size([3, 5, 2, 6]))
    """

    def __init__(self, input_size: int, hidden_size: int, num_layers: int = 1, ensemble_size: int = 1):
        super().__init__()
        self.hidden_size, self.num_layers = hidden_size, num_layers
        bound = 1.0 / math.sqrt(hidden_size)
        for layer in range(num_layers):  # nn.GRU's order and initialisation
            width = input_size if layer == 0 else hidden_size
            for name, shape in ((f"weight_ih_l{layer}", (3 * hidden_size, width)),
                                (f"weight_hh_l{layer}", (3 * hidden_size, hidden_size)),
                                (f"bias_ih_l{layer}", (3 * hidden_size,)),
                                (f"bias_hh_l{layer}", (3 * hidden_size,))):
                param = nn.Parameter(torch.empty(ensemble_size, *shape))
                nn.init.uniform_(param, -bound, bound)
                self.register_parameter(name, param)

    def _layer(self, i: int) -> list[torch.Tensor]:
        return [getattr(self, f"{kind}_l{i}") for kind in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")]

    def forward(self, inputs: torch.Tensor, hidden: torch.Tensor, every_step: bool = False):
        """inputs ``[K, N, T, in]``, hidden ``[K, N, layers, H]`` -> outputs ``[K, N, T, H]``, last ``[K, N, layers, H]``.

        ``every_step=True``: instead of the last hidden state, every step's ``[K, N, T, layers, H]``
        (the state after reading step ``t``), for chains that branch off the sequence.
        """
        if self.weight_ih_l0.shape[0] == 1:
            # one fused call for all layers, or (every_step) one per layer, whose outputs are its states
            groups = [range(self.num_layers)] if not every_step else [[i] for i in range(self.num_layers)]
            x, states = inputs[0], []
            for layers in groups:
                params = [p[0] for i in layers for p in self._layer(i)]
                h0 = hidden[0, :, layers[0]:layers[-1] + 1].transpose(0, 1).contiguous()
                x, last = torch.gru(x, h0, params, True, len(layers), 0.0, self.training, False, True)
                states.append(x)
            if every_step:
                return x.unsqueeze(0), torch.stack(states, 2).unsqueeze(0)
            return x.unsqueeze(0), last.transpose(0, 1).unsqueeze(0)
        K, N, T, _ = inputs.shape
        H = self.hidden_size
        x, lasts, states = inputs, [], []
        for i, h in enumerate(hidden.unbind(2)):
            w_ih, w_hh, b_ih, b_hh = self._layer(i)
            gates_x = torch.baddbmm(b_ih.unsqueeze(1), x.reshape(K, N * T, -1), w_ih.transpose(1, 2))
            steps = []
            # unbind, not indexing: the backward of T index ops would allocate T full-size zeros
            for gx in gates_x.reshape(K, N, T, 3 * H).unbind(2):
                gh = torch.baddbmm(b_hh.unsqueeze(1), h, w_hh.transpose(1, 2))
                xr, xz, xn = gx.chunk(3, -1)
                hr, hz, hn = gh.chunk(3, -1)
                r, z = torch.sigmoid(xr + hr), torch.sigmoid(xz + hz)
                n = torch.tanh(xn + r * hn)
                h = n + z * (h - n)  # (1 - z) * n + z * h
                steps.append(h)
            x = torch.stack(steps, 2)
            lasts.append(h)
            states.append(x)
        return x, torch.stack(states if every_step else lasts, 2 + every_step)


class PolicyEncoder(nn.Module):
    """GRU over ``(normalised s_{t-1}, a_{t-1})`` with a residual connection and LayerNorm.

    Inputs are ``[K, N, T, in_dim]`` and hidden states ``[K, N, layers, H]`` (members first,
    then TorchRL's ``[N, layers, H]`` layout).
    """

    def __init__(self, in_dim: int, hidden_size: int, num_layers: int, embedding_size: int,
                 ensemble_size: int = 1):
        super().__init__()
        self.input_layer = EnsembleLinear(in_dim, hidden_size, ensemble_size)
        self.gru = EnsembleGRU(hidden_size, hidden_size, num_layers, ensemble_size)
        self.norm = EnsembleLayerNorm(hidden_size, ensemble_size)
        self.output_layer = EnsembleLinear(hidden_size, embedding_size, ensemble_size)

    def forward(self, inputs: torch.Tensor, hidden: torch.Tensor, every_step: bool = False):
        """inputs ``[K, N, T, in_dim]``, hidden ``[K, N, layers, H]`` -> z ``[K, N, T, E]``, last
        hidden (``every_step``: every step's, as :class:`EnsembleGRU`)."""
        e = F.silu(self.input_layer(inputs))
        g, last = self.gru(e, hidden, every_step)
        return self.output_layer(self.norm(e + g)), last
