"""Masked self-attention over each robot's neighbour tokens, several independent stacks fused in one.

LEMURS builds its energy, dissipation and interconnection coefficients with three separate
attention modules. On a CPU such tiny networks cost their number of operations, not their size, so
:class:`FusedMaskedAttention` evaluates ``G`` independent stacks as one computation, and only on
the tokens that exist: a :class:`NeighbourGraph` lists every observer's neighbour tokens (all
observers of all samples in one flat list) and every (query, key) pair of tokens of one observer.
Non-neighbours are never tokens, so nothing can depend on them.

One layer, per stack and observer, on tokens ``Z`` (``T x d``)::

    [Q, K, V, U] = Z W + b                  (one product for all stacks: block-diagonal W)
    A = softmax over the observer's tokens of Q K^T
    Z' = tanh(U + A V)

``U`` carries each token's own features past the attention average. The head is linear. The
``1/sqrt(w)`` scale of the scores is left to the learned query weights.

On CPU the ``fast`` policy runs the same computation as compiled kernels
(:mod:`cilm_policy.fast_step`); :class:`FusedMaskedAttention` is its PyTorch form, used on other
devices and wherever gradients of gradients are needed.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import torch
from torch import nn

from cilm_policy.kernels import neighbour_lists


@dataclass
class NeighbourGraph:
    """Flat token and (query, key) pair lists of a neighbour mask; all int64 index tensors.

    Every observer's tokens are contiguous in the token list (observer-major, robots in index
    order), and every token attends to all tokens of its observer, itself included.

    Args:
        n_robots: Tokens per observer before masking (the team size ``n``).
        token: ``(E,)`` flat index ``observer * n + robot`` of every token.
        observer: ``(E,)`` the observer (``b * n + i``) each token belongs to.
        own_token: ``(M,)`` position in the token list of each observer's own token.
        query: ``(P,)`` the query token of every pair; pairs are sorted by query.
        key: ``(P,)`` the key token of every pair.
        pair_start: ``(E + 1,)`` token ``e``'s pairs are ``pair_start[e]:pair_start[e + 1]``.
    """

    n_robots: int
    token: torch.Tensor
    observer: torch.Tensor
    own_token: torch.Tensor
    query: torch.Tensor
    key: torch.Tensor
    pair_start: torch.Tensor

    @classmethod
    def from_mask(cls, mask: torch.Tensor) -> NeighbourGraph:
        """Build the lists from a bool ``(..., n, n)`` mask whose diagonal is true.

        On CPU one compiled loop does it; elsewhere :meth:`from_mask_on_device`.
        """
        n = mask.shape[-1]
        if mask.device.type == "cpu":
            return cls(n, *neighbour_lists(mask.reshape(-1, n).contiguous()))
        return cls.from_mask_on_device(mask)

    @classmethod
    def from_mask_on_device(cls, mask: torch.Tensor) -> NeighbourGraph:
        """:meth:`from_mask` as a dozen tensor operations, on the mask's device."""
        n = mask.shape[-1]
        flat = mask.reshape(-1, n)
        counts = flat.sum(dim=1)
        token = flat.reshape(-1).nonzero().squeeze(1)
        observer = torch.div(token, n, rounding_mode="floor")
        own_token = (token - observer * n == observer % n).nonzero().squeeze(1)
        # Observer m owns counts[m]^2 pairs, enumerated as (query, key) = divmod(rank, counts[m]).
        pairs = counts.square()
        pair_observer = torch.repeat_interleave(pairs)
        rank = (
            torch.arange(pair_observer.shape[0], device=mask.device)
            - (pairs.cumsum(0) - pairs)[pair_observer]
        )
        size = counts[pair_observer]
        local_query = torch.div(rank, size, rounding_mode="floor")
        first = (counts.cumsum(0) - counts)[pair_observer]
        pair_start = torch.cat([counts.new_zeros(1), counts[observer].cumsum(0)])
        return cls(
            n_robots=n,
            token=token,
            observer=observer,
            own_token=own_token,
            query=first + local_query,
            key=first + rank - local_query * size,
            pair_start=pair_start,
        )

    @property
    def n_tokens(self) -> int:
        return self.token.shape[0]


@functools.cache
def _stack_sum(n_modules: int, width: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``(G w, G)`` 0/1 matrix: a product with it sums each stack's ``w`` units (cached: built once)."""
    return torch.eye(n_modules, dtype=dtype, device=device).repeat_interleave(width, dim=0)


class FusedMaskedAttention(nn.Module):
    """``n_modules`` independent masked self-attention stacks with a shared input.

    Args:
        n_modules: Number of independent stacks ``G``.
        in_features: Features per input token ``F``.
        width: Hidden width ``w`` of every layer.
        depth: Number of attention layers (>= 1).
        out_features: Outputs per token of each stack's linear head.
    """

    def __init__(self, n_modules: int, in_features: int, width: int, depth: int, out_features: int):
        super().__init__()
        if min(n_modules, in_features, width, depth, out_features) < 1:
            raise ValueError(
                "attention sizes must be >= 1, got "
                f"{n_modules=}, {in_features=}, {width=}, {depth=}, {out_features=}"
            )
        self.n_modules = n_modules
        self.width = width
        self.out_features = out_features
        sizes = [in_features] + [width] * (depth - 1)
        # Per stack g: weights (d_in, [q, k, v, u], w); biases ([q, k, v, u], w).
        self.layer_weights = nn.ParameterList(
            [nn.Parameter(torch.empty(n_modules, d, 4, width)) for d in sizes]
        )
        self.layer_biases = nn.ParameterList([nn.Parameter(torch.empty(4, n_modules, width)) for _ in sizes])
        self.head_weight = nn.Parameter(torch.empty(n_modules, width, out_features))
        self.head_bias = nn.Parameter(torch.empty(n_modules, out_features))
        self._reused: dict[str, list[torch.Tensor]] | None = None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """``nn.Linear``'s default: uniform in ``±1/sqrt(fan_in)`` for weights and biases."""
        pairs = [*zip(self.layer_weights, self.layer_biases, strict=True), (self.head_weight, self.head_bias)]
        for weight, bias in pairs:
            bound = 1.0 / math.sqrt(weight.shape[1])
            nn.init.uniform_(weight, -bound, bound)
            nn.init.uniform_(bias, -bound, bound)

    @contextlib.contextmanager
    def reuse_weights(self) -> Iterator[None]:
        """Build the fused or stacked parameter lists once for every call inside the block.

        A rollout calls the network once per step with the same parameters; building the lists
        once (inside the autograd graph, so gradients still reach the parameters) saves their
        construction and its backward at every step.
        """
        self._reused = {}
        try:
            yield
        finally:
            self._reused = None

    def _reuse(self, name: str, build: Callable[[], list[torch.Tensor]]) -> list[torch.Tensor]:
        if self._reused is None:
            return build()
        if name not in self._reused:
            self._reused[name] = build()
        return self._reused[name]

    def _fuse_weights(self) -> list[torch.Tensor]:
        """One matrix per layer and the head, mapping all stacks at once.

        Layer outputs are ordered ``(q/k/v/u, stack, unit)`` so that Q, K, V and U are slices;
        hidden states and head outputs are ordered ``(stack, unit)``.
        """
        g, w = self.n_modules, self.width
        first = self.layer_weights[0]
        eye = torch.eye(g, dtype=first.dtype, device=first.device)
        fused = [first.permute(1, 2, 0, 3).reshape(first.shape[1], 4 * g * w)]
        fused += [
            torch.einsum("gikw,gh->gikhw", weight, eye).reshape(g * w, 4 * g * w)
            for weight in self.layer_weights[1:]
        ]
        fused.append(
            torch.einsum("gwo,gh->gwho", self.head_weight, eye).reshape(g * w, g * self.out_features)
        )
        return fused

    def fused_parameters(self) -> list[torch.Tensor]:
        """``[W_1, b_1, ..., W_depth, b_depth, W_head, b_head]``: every layer's fused matrix and flat bias.

        A layer maps ``(E, d)`` hidden states to ``[Q | K | V | U]`` ``(E, 4 G w)`` as ``Z W + b``;
        the head maps ``(E, G w)`` to ``(E, G out_features)``. Differentiable in the parameters.
        """
        return self._reuse("fused", self._fuse_parameters)

    def _fuse_parameters(self) -> list[torch.Tensor]:
        biases = [bias.reshape(-1) for bias in [*self.layer_biases, self.head_bias]]
        return [tensor for pair in zip(self._fuse_weights(), biases, strict=True) for tensor in pair]

    def stacked_parameters(self) -> list[torch.Tensor]:
        """``[W_1, b_1, ..., W_depth, b_depth, W_head, b_head]`` per stack, views of the parameters.

        Layer weights are ``(G, d, 4 w)`` (columns ``[Q | K | V | U]``), biases ``(G, 1, 4 w)``; the
        head is ``(G, w, out_features)`` and ``(G, 1, out_features)``: a layer of stack ``g`` is
        ``Z_g W[g] + b[g]``, a batched product over the stacks. Differentiable in the parameters.
        """
        return self._reuse("stacked", self._stack_parameters)

    def _stack_parameters(self) -> list[torch.Tensor]:
        g = self.n_modules
        stacked = []
        for weight, bias in zip(self.layer_weights, self.layer_biases, strict=True):
            stacked += [weight.reshape(g, weight.shape[1], -1), bias.transpose(0, 1).reshape(g, 1, -1)]
        return stacked + [self.head_weight, self.head_bias[:, None]]

    def forward(self, tokens: torch.Tensor, graph: NeighbourGraph) -> torch.Tensor:
        """Run all stacks.

        Args:
            tokens: ``(E, F)`` features of the graph's tokens.
            graph: Which tokens attend to which.

        Returns:
            ``(E, G, out_features)``.
        """
        units = self.n_modules * self.width
        *layers, head_weight, head_bias = self.fused_parameters()
        hidden = tokens
        for weight, bias in zip(layers[::2], layers[1::2], strict=True):
            projected = torch.addmm(bias, hidden, weight)
            hidden = torch.tanh(projected[:, 3 * units :] + self.attend(projected[:, : 3 * units], graph))
        coefficients = torch.addmm(head_bias, hidden, head_weight)
        return coefficients.view(tokens.shape[0], self.n_modules, self.out_features)

    def attend(self, qkv: torch.Tensor, graph: NeighbourGraph) -> torch.Tensor:
        """Softmax attention of every token over its observer's tokens, as PyTorch operations.

        Args:
            qkv: ``(E, 3 G w)`` queries, keys and values.
            graph: The token pairs.

        Returns:
            ``(E, G w)``.
        """
        g, w = self.n_modules, self.width
        stack_sum = _stack_sum(g, w, qkv.dtype, qkv.device)
        n_tokens, n_pairs = qkv.shape[0], graph.query.shape[0]
        keys_values = qkv[:, g * w :].index_select(0, graph.key)
        scores = (qkv[:, : g * w].index_select(0, graph.query) * keys_values[:, : g * w]) @ stack_sum
        # Subtracting each query's largest score (a constant per softmax, so detached) avoids overflow.
        largest = scores.new_full((n_tokens, g), -torch.inf)
        largest = largest.scatter_reduce(0, graph.query[:, None].expand(-1, g), scores.detach(), "amax")
        weights = (scores - largest.index_select(0, graph.query)).exp()
        weighted = (weights[:, :, None] * keys_values[:, g * w :].view(n_pairs, g, w)).view(n_pairs, g * w)
        # One scatter sums both the weighted values and the softmax denominators.
        sums = torch.cat([weighted, weights], dim=1)
        sums = sums.new_zeros(n_tokens, sums.shape[1]).index_add(0, graph.query, sums)
        return (sums[:, : g * w].view(n_tokens, g, w) / sums[:, g * w :, None]).view(n_tokens, g * w)
