"""Compiled CPU kernels for the masked attention of :mod:`cilm_policy.attention`.

The attention of every token over its observer's tokens is a few hundred floating-point
operations per token, but as PyTorch operations a layer is about fifteen gathers, scatters and
small products forward and twice as many backward, each paying a dispatch cost that dwarfs its
work. :class:`AttentionLayer` computes a whole layer after its input projection,
``tanh(U + softmax(Q K^T) V)``, in one numba loop forward and one backward.

Its backward is not itself differentiable, so it serves the ``fast`` energy gradient; the
``exact`` one, which differentiates the network twice, uses the PyTorch composition.
``tests/test_policy_attention.py`` checks that both agree, values and gradients.

:func:`neighbour_lists` builds the token and pair lists of a neighbour mask in one loop too.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

# Reassociation and contraction let LLVM vectorise the short loops; no assumptions on inf or NaN.
_FASTMATH = {"reassoc", "contract", "arcp", "nsz"}


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _forward(projected, pair_start, key, n_stacks, width):
    """The pre-activations ``U + A V`` (tanh is left to PyTorch's vectorised kernel) and ``A``."""
    n_tokens = projected.shape[0]
    units = n_stacks * width
    hidden = np.empty((n_tokens, units), dtype=projected.dtype)
    weights = np.empty((key.shape[0], n_stacks), dtype=projected.dtype)
    mixed = np.empty(units, dtype=projected.dtype)
    for token in range(n_tokens):
        first, last = pair_start[token], pair_start[token + 1]
        query = projected[token, :units]
        for pair in range(first, last):
            keys = projected[key[pair], units : 2 * units]
            for stack in range(n_stacks):
                score = 0.0
                for unit in range(stack * width, (stack + 1) * width):
                    score += query[unit] * keys[unit]
                weights[pair, stack] = score
        for stack in range(n_stacks):
            largest = weights[first, stack]
            for pair in range(first + 1, last):
                largest = max(largest, weights[pair, stack])
            total = 0.0
            for pair in range(first, last):
                value = np.exp(weights[pair, stack] - largest)
                weights[pair, stack] = value
                total += value
            for pair in range(first, last):
                weights[pair, stack] /= total
        mixed[:] = projected[token, 3 * units :]
        for pair in range(first, last):
            values = projected[key[pair], 2 * units : 3 * units]
            for stack in range(n_stacks):
                weight = weights[pair, stack]
                for unit in range(stack * width, (stack + 1) * width):
                    mixed[unit] += weight * values[unit]
        hidden[token] = mixed
    return hidden, weights


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _backward(grad_hidden, projected, hidden, weights, pair_start, key, n_stacks, width):
    n_tokens = projected.shape[0]
    units = n_stacks * width
    grad = np.zeros(projected.shape, dtype=projected.dtype)
    grad_weight = np.empty(key.shape[0], dtype=projected.dtype)
    grad_mixed = np.empty(units, dtype=projected.dtype)
    for token in range(n_tokens):
        first, last = pair_start[token], pair_start[token + 1]
        for unit in range(units):
            value = grad_hidden[token, unit] * (1.0 - hidden[token, unit] * hidden[token, unit])
            grad_mixed[unit] = value
            grad[token, 3 * units + unit] = value
        for stack in range(n_stacks):
            expected = 0.0
            for pair in range(first, last):
                other = key[pair]
                weight = weights[pair, stack]
                dot = 0.0
                for unit in range(stack * width, (stack + 1) * width):
                    dot += grad_mixed[unit] * projected[other, 2 * units + unit]
                    grad[other, 2 * units + unit] += weight * grad_mixed[unit]
                grad_weight[pair] = dot
                expected += weight * dot
            for pair in range(first, last):
                other = key[pair]
                grad_score = weights[pair, stack] * (grad_weight[pair] - expected)
                for unit in range(stack * width, (stack + 1) * width):
                    grad[token, unit] += grad_score * projected[other, units + unit]
                    grad[other, units + unit] += grad_score * projected[token, unit]
    return grad


@numba.njit(cache=True, nogil=True)
def _neighbour_lists(mask):
    n_observers, n = mask.shape
    counts = mask.sum(axis=1)
    n_tokens = counts.sum()
    n_pairs = (counts * counts).sum()
    token = np.empty(n_tokens, dtype=np.int64)
    observer = np.empty(n_tokens, dtype=np.int64)
    own_token = np.empty(n_observers, dtype=np.int64)
    query = np.empty(n_pairs, dtype=np.int64)
    key = np.empty(n_pairs, dtype=np.int64)
    pair_start = np.empty(n_tokens + 1, dtype=np.int64)
    position, pair = 0, 0
    for m in range(n_observers):
        first = position
        for j in range(n):
            if mask[m, j]:
                token[position] = m * n + j
                observer[position] = m
                if j == m % n:
                    own_token[m] = position
                position += 1
        for q in range(first, position):
            pair_start[q] = pair
            for k in range(first, position):
                query[pair] = q
                key[pair] = k
                pair += 1
    pair_start[n_tokens] = pair
    return token, observer, own_token, query, key, pair_start


def neighbour_lists(mask: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``token, observer, own_token, query, key, pair_start`` of a CPU bool ``(M, n)`` mask.

    The fields of :class:`~cilm_policy.attention.NeighbourGraph`, in its order and conventions.
    """
    return tuple(torch.from_numpy(array) for array in _neighbour_lists(mask.numpy()))


class AttentionLayer(torch.autograd.Function):
    """``tanh(U + A V)`` with ``A`` the softmax of ``Q K^T`` over each token's pairs (CPU only).

    ``forward(projected (E, 4 G w), pair_start (E + 1,), key (P,), n_stacks, width) -> (E, G w)``
    with ``projected = [Q | K | V | U]``, each ``(stack, unit)``-ordered; token ``e`` attends to
    ``key[pair_start[e]:pair_start[e + 1]]``.
    """

    @staticmethod
    def forward(ctx, projected, pair_start, key, n_stacks, width):
        projected = projected.detach().contiguous()
        hidden, weights = _forward(projected.numpy(), pair_start.numpy(), key.numpy(), n_stacks, width)
        hidden = torch.from_numpy(hidden).tanh_()
        ctx.save_for_backward(projected, hidden, torch.from_numpy(weights), pair_start, key)
        ctx.sizes = (n_stacks, width)
        return hidden

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_hidden):
        projected, hidden, weights, pair_start, key = ctx.saved_tensors
        grad = _backward(
            grad_hidden.contiguous().numpy(),
            projected.numpy(),
            hidden.numpy(),
            weights.numpy(),
            pair_start.numpy(),
            key.numpy(),
            *ctx.sizes,
        )
        return torch.from_numpy(grad), None, None, None, None
