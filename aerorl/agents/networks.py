"""Multilayer perceptrons with a leading *member* axis: E independent networks in one module.

Every weight carries the member axis first, ``(E, in, out)``, and a forward pass is one batched
matrix product per layer (``torch.baddbmm``), so that E seeds train in one process for the cost of
little more than one. With E = 1 these are ordinary MLPs. Members never share a parameter.

An EnsembleMLP owns one flat tensor, ``flat``, and allocates its parameters as consecutive views
of it (layer 0's weight, its bias, layer 1's weight, ..., the order of ``parameters()``), so that
an optimiser step or a Polyak average is one kernel over ``flat`` (see aerorl.agents.optim).
``.to()``/``.double()`` and ``copy.deepcopy`` keep the parameters views of the (new) flat tensor;
``load_state_dict`` copies into it (``assign=True`` would break the views: not supported).
"""

from __future__ import annotations

import copy
import math
from typing import Sequence

import torch
from torch import nn

from aerorl.agents.optim import MemberExpander


class EnsembleLinear(nn.Module):
    """``y[e] = x[e] @ W[e] + b[e]`` for each member e; x is (E, B, in).

    ``storage``: a flat tensor of ``members * (in_features + 1) * out_features`` elements that the
    weight and then the bias are views of (an EnsembleMLP's ``flat``); default, their own.
    """

    def __init__(self, members: int, in_features: int, out_features: int, generator: torch.Generator | None = None,
                 storage: torch.Tensor | None = None):
        super().__init__()
        n_weight = members * in_features * out_features
        if storage is None:
            storage = torch.empty(n_weight + members * out_features)
        self.weight = nn.Parameter(storage[:n_weight].view(members, in_features, out_features))
        self.bias = nn.Parameter(storage[n_weight:].view(members, 1, out_features))
        # The default initialisation of torch.nn.Linear: U(-1/sqrt(in), 1/sqrt(in)) for both.
        bound = 1.0 / math.sqrt(in_features)
        with torch.no_grad():
            self.weight.uniform_(-bound, bound, generator=generator)
            self.bias.uniform_(-bound, bound, generator=generator)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """ReLU hidden layers, then a linear output layer (activation applied by the caller).

    ``flat``: the one tensor all parameters are views of (see the module docstring).
    """

    def __init__(self, members: int, in_dim: int, out_dim: int, hidden_sizes: Sequence[int],
                 generator: torch.Generator | None = None):
        super().__init__()
        sizes = [in_dim, *hidden_sizes, out_dim]
        shapes = list(zip(sizes[:-1], sizes[1:]))
        counts = [members * (a + 1) * b for a, b in shapes]
        self.flat = torch.empty(sum(counts))
        self.layers = nn.ModuleList(EnsembleLinear(members, a, b, generator, storage)
                                    for (a, b), storage in zip(shapes, self.flat.split(counts)))
        self._expanders = {}

    def member_expander(self, members: int) -> MemberExpander:
        """Spreads per-member factors over ``flat`` (E = ``members``; cached)."""
        if members not in self._expanders:
            self._expanders[members] = MemberExpander(list(self.parameters()), members)
        return self._expanders[members]

    def _views(self, flat: torch.Tensor) -> list:
        """Views of ``flat`` shaped like the parameters, in their order."""
        return [v.view(p.shape) for v, p in zip(flat.split([p.numel() for p in self.parameters()]), self.parameters())]

    def _apply(self, fn, recurse=True):
        # .to(), .double(), .cuda(): convert the flat tensor, and the parameters become views of it
        flat = fn(self.flat)
        if flat is not self.flat:
            for p, view in zip(self.parameters(), self._views(flat)):
                p.data = view
                if p.grad is not None:
                    p.grad = fn(p.grad)
            self.flat = flat
        return self

    def __deepcopy__(self, memo):
        # a copy of the flat tensor, and Parameters that are views of it, are what the copy holds
        flat = self.flat.clone()
        memo[id(self.flat)] = flat
        for p, view in zip(self.parameters(), self._views(flat)):
            memo[id(p)] = nn.Parameter(view, requires_grad=p.requires_grad)
        new = type(self).__new__(type(self))
        memo[id(self)] = new
        new.__dict__.update(copy.deepcopy(self.__dict__, memo))
        return new

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # The layer math inline (no nn.Module call per layer): this is the hot path of training.
        layers = self.layers._modules.values()
        last = len(layers) - 1
        for i, layer in enumerate(layers):
            x = torch.baddbmm(layer.bias, x, layer.weight)
            if i < last:
                x = x.relu_()  # in place: baddbmm's backward does not need its output
        return x


class Critics(nn.Module):
    """``n`` state-action value networks per member (twin critics: n = 2), evaluated together.

    ``forward(obs (E, B, o), act (E, B, a)) -> (E, n, B)``.
    """

    def __init__(self, members: int, n: int, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int],
                 generator: torch.Generator | None = None):
        super().__init__()
        self.members, self.n = members, n
        self.net = EnsembleMLP(members * n, obs_dim + act_dim, 1, hidden_sizes, generator)

    def inputs(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """The input of the stacked value networks: (E * n, B, obs_dim + act_dim)."""
        x = torch.cat([obs, act], dim=-1)
        E, B, D = x.shape
        if self.n > 1:
            x = x.unsqueeze(1).expand(E, self.n, B, D).reshape(E * self.n, B, D)
        return x

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net.forward(self.inputs(obs, act)).view(obs.shape[0], self.n, -1)

    @property
    def flat(self) -> torch.Tensor:
        """The flat tensor the critics' parameters are views of (the stacked network's)."""
        return self.net.flat

    def member_expander(self, members: int) -> MemberExpander:
        return self.net.member_expander(members)


# ----------------------------------------------------------------------------------------- by hand
# The update's hot path computes some gradients by hand rather than through autograd: for these
# tiny networks the cost of a step is the number of tensor operations, and a hand-written backward
# of an MLP is three kernels per layer with no graph to build. ``layers`` are (weight, bias) pairs
# of EnsembleLinear layers (or views of them, e.g. one critic of each member); ReLU hidden layers.


def layer_params(mlp: EnsembleMLP) -> list:
    """The (weight, bias) pairs of an EnsembleMLP's layers, input layer first."""
    return [(layer.weight, layer.bias) for layer in mlp.layers._modules.values()]


def mlp_forward_saving(layers: list, x: torch.Tensor) -> tuple[torch.Tensor, list]:
    """Forward pass (no autograd graph) returning the output and every layer's input."""
    inputs = []
    last = len(layers) - 1
    for i, (w, b) in enumerate(layers):
        inputs.append(x)
        x = torch.baddbmm(b, x, w)
        if i < last:
            x = x.relu_()
    return x, inputs


def mlp_backward(layers: list, inputs: list, dy: torch.Tensor, grads: list | None = None,
                 input_grad: bool = False) -> torch.Tensor | None:
    """Backward pass of :func:`mlp_forward_saving` for the output gradient ``dy``.

    ``grads``: None, or tensors [dW0, db0, dW1, db1, ...] written in place (e.g. views of an
    optimiser's flat gradient buffer). Returns the gradient of the input if ``input_grad``.
    """
    aten = torch.ops.aten
    for i in range(len(layers) - 1, -1, -1):
        w = layers[i][0]
        x = inputs[i]
        if grads is not None:
            torch.bmm(x.transpose(1, 2), dy, out=grads[2 * i])
            torch.sum(dy, dim=1, keepdim=True, out=grads[2 * i + 1])
        if i > 0:
            dy = aten.threshold_backward(torch.bmm(dy, w.transpose(1, 2)), x, 0)  # x: the ReLU output
        elif input_grad:
            return torch.bmm(dy, w.transpose(1, 2))
    return None
