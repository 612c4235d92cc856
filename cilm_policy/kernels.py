"""Compiled CPU kernels for the hot loop of the LEMURS policy.

The attention of every token over its observer's tokens is a few hundred floating-point
operations per token, but as PyTorch operations a layer is about fifteen gathers, scatters and
small products forward and twice as many backward, each paying a dispatch cost that dwarfs its
work. So, on CPU:

- :class:`AttentionLayer` computes a layer after its input projection,
  ``tanh(U + softmax(Q K^T) V)`` (:mod:`cilm_policy.attention`), in one numba loop forward and one
  backward;
- :class:`FastField` computes the ``fast`` closed-form energy gradient and each robot's own row of
  the port-Hamiltonian field (:mod:`cilm_policy.hamiltonian`) the same way;
- :func:`neighbour_lists` builds the token and pair lists of a neighbour mask in one loop.

The backwards are not themselves differentiable, so the ``exact`` energy gradient, which
differentiates the network twice, uses the PyTorch compositions, as do other devices.
``tests/test_policy_attention.py`` checks kernels and compositions against each other, values and
gradients.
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


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _field_forward(states, coefficients, observer, own_token, eps):
    """Closed-form ``grad H`` per token, ``w = sum_j L_ij^T grad_j`` per observer and the own rows."""
    n_tokens, n_observers = states.shape[0], own_token.shape[0]
    gradient = np.empty((n_tokens, 4), dtype=states.dtype)
    projected = np.empty((n_tokens, 4), dtype=states.dtype)
    w = np.zeros((n_observers, 8), dtype=states.dtype)
    for e in range(n_tokens):
        for c in range(4):
            value = 0.0
            for k in range(4):
                value += coefficients[e, 0, 4 * k + c] * states[e, k]
            projected[e, c] = value
        for k in range(4):
            value = eps * states[e, k]
            for c in range(4):
                value += coefficients[e, 0, 4 * k + c] * projected[e, c]
            gradient[e, k] = value
        m = observer[e]
        for stack in range(2):
            for c in range(4):
                value = 0.0
                for k in range(4):
                    value += coefficients[e, 1 + stack, 4 * k + c] * gradient[e, k]
                w[m, 4 * stack + c] += value
    velocity = np.empty((n_observers, 2), dtype=states.dtype)
    for m in range(n_observers):
        own = own_token[m]
        for row in range(2):
            value = -gradient[own, row]
            for c in range(4):
                # Lambda w = [-w_B, w_Q, -w_P].
                value -= coefficients[own, 1, 4 * (2 + row) + c] * w[m, c]
            for c in range(2):
                value += coefficients[own, 2, 4 * (2 + row) + c] * w[m, 6 + c]
                value -= coefficients[own, 2, 4 * (2 + row) + 2 + c] * w[m, 4 + c]
            velocity[m, row] = value
    return velocity, gradient, projected, w


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _field_backward(grad_velocity, states, coefficients, observer, own_token, eps, gradient, projected, w):
    n_tokens, n_observers = states.shape[0], own_token.shape[0]
    grad_states = np.zeros((n_tokens, 4), dtype=states.dtype)
    grad_coefficients = np.zeros(coefficients.shape, dtype=states.dtype)
    grad_gradient = np.zeros((n_tokens, 4), dtype=states.dtype)
    grad_w = np.zeros((n_observers, 8), dtype=states.dtype)
    for m in range(n_observers):
        own = own_token[m]
        for row in range(2):
            g = grad_velocity[m, row]
            grad_gradient[own, row] -= g
            for c in range(4):
                grad_coefficients[own, 1, 4 * (2 + row) + c] -= g * w[m, c]
                grad_w[m, c] -= g * coefficients[own, 1, 4 * (2 + row) + c]
            for c in range(2):
                grad_coefficients[own, 2, 4 * (2 + row) + c] += g * w[m, 6 + c]
                grad_w[m, 6 + c] += g * coefficients[own, 2, 4 * (2 + row) + c]
                grad_coefficients[own, 2, 4 * (2 + row) + 2 + c] -= g * w[m, 4 + c]
                grad_w[m, 4 + c] -= g * coefficients[own, 2, 4 * (2 + row) + 2 + c]
    for e in range(n_tokens):
        m = observer[e]
        for stack in range(2):
            for c in range(4):
                upstream = grad_w[m, 4 * stack + c]
                for k in range(4):
                    grad_coefficients[e, 1 + stack, 4 * k + c] += upstream * gradient[e, k]
                    grad_gradient[e, k] += upstream * coefficients[e, 1 + stack, 4 * k + c]
        for k in range(4):
            upstream = grad_gradient[e, k]
            grad_states[e, k] += eps * upstream
            for c in range(4):
                grad_coefficients[e, 0, 4 * k + c] += upstream * projected[e, c]
        for c in range(4):
            upstream = 0.0
            for k in range(4):
                upstream += coefficients[e, 0, 4 * k + c] * grad_gradient[e, k]
            for k in range(4):
                grad_coefficients[e, 0, 4 * k + c] += states[e, k] * upstream
                grad_states[e, k] += coefficients[e, 0, 4 * k + c] * upstream
    return grad_states, grad_coefficients


class FastField(torch.autograd.Function):
    """The ``fast`` closed loop in one kernel: ``grad H = (C C^T + eps I) s`` per token, then the
    velocity part of each observer's own row of ``(J - R) grad H`` (CPU only).

    ``forward(states (E, 4), coefficients (E, 3, 16), observer (E,), own_token (M,), eps) -> (M, 2)``,
    with the layouts of :mod:`cilm_policy.hamiltonian`.
    """

    @staticmethod
    def forward(ctx, states, coefficients, observer, own_token, eps):
        states, coefficients = states.detach().contiguous(), coefficients.detach().contiguous()
        arrays = (states.numpy(), coefficients.numpy(), observer.numpy(), own_token.numpy(), eps)
        velocity, *saved = _field_forward(*arrays)
        ctx.save_for_backward(states, coefficients, observer, own_token)
        ctx.eps, ctx.intermediates = eps, saved
        return torch.from_numpy(velocity)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_velocity):
        states, coefficients, observer, own_token = ctx.saved_tensors
        grad_states, grad_coefficients = _field_backward(
            grad_velocity.contiguous().numpy(),
            states.numpy(),
            coefficients.numpy(),
            observer.numpy(),
            own_token.numpy(),
            ctx.eps,
            *ctx.intermediates,
        )
        return torch.from_numpy(grad_states), torch.from_numpy(grad_coefficients), None, None, None
