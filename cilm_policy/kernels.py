"""Compiled CPU kernels for the hot loop of the ``fast`` LEMURS policy.

The attention of every token over its observer's tokens is a few hundred floating-point
operations per token, but as PyTorch operations a layer is about fifteen gathers, scatters and
small products forward and twice as many backward, each paying a dispatch cost that dwarfs its
work. These numba loops do each such stage in one pass, forward and backward:

- :func:`token_features`: the network input of every neighbour token from the global state
  (:mod:`cilm_policy.observation`);
- :func:`attention_kernels`: a layer after its input projection, ``U + softmax(Q K^T) V``
  (:mod:`cilm_policy.attention`);
- :func:`field_forward`: the ``fast`` closed-form energy gradient and each robot's own row of the
  port-Hamiltonian field (:mod:`cilm_policy.hamiltonian`);
- :func:`neighbour_lists`: the token and pair lists of a neighbour mask.

:mod:`cilm_policy.fast_step` chains them into one autograd function per control step. The
backwards are not themselves differentiable, so the ``exact`` energy gradient, which
differentiates the network twice, uses the PyTorch compositions, as do other devices.
``tests/test_policy_attention.py`` checks the two against each other, values and gradients.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numba
import numpy as np
import torch

# Reassociation and contraction let LLVM vectorise the short loops; no assumptions on inf or NaN.
_FASTMATH = {"reassoc", "contract", "arcp", "nsz"}


@functools.cache
def attention_kernels(n_stacks: int, width: int) -> tuple[Callable, Callable]:
    """The compiled forward and backward of an attention layer of ``n_stacks`` stacks of ``width`` units.

    ``forward(projected, pair_start, key) -> (mixed, weights)``: ``projected`` is ``(E, G, 4 w)``,
    each stack's ``[Q | K | V | U]``; token ``e`` attends to ``key[pair_start[e]:pair_start[e + 1]]``;
    ``mixed`` ``(E, G, w)`` is ``U + A V`` (tanh is left to PyTorch's vectorised kernel) and
    ``weights`` ``(P, G)`` is ``A``.

    ``backward(grad_hidden, projected, hidden, weights, pair_start, key) -> (E, G, 4 w)``: the
    gradient of the projection from that of the layer's output ``hidden = tanh(U + A V)``.

    The sizes are constants of the loops, so that LLVM unrolls and vectorises them; each pair of
    sizes is compiled (and cached on disk) once. A token alone in its neighbourhood attends only
    to itself with weight 1, so its scores and their gradients are skipped.
    """

    @numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
    def forward(projected, pair_start, key):
        n_tokens = projected.shape[0]
        mixed = np.empty((n_tokens, n_stacks, width), dtype=projected.dtype)
        weights = np.empty((key.shape[0], n_stacks), dtype=projected.dtype)
        zero = projected.dtype.type(0)
        for token in range(n_tokens):
            first, last = pair_start[token], pair_start[token + 1]
            if last - first == 1:
                for stack in range(n_stacks):
                    weights[first, stack] = 1
                    for unit in range(width):
                        value = projected[token, stack, 2 * width + unit]
                        mixed[token, stack, unit] = projected[token, stack, 3 * width + unit] + value
                continue
            for stack in range(n_stacks):
                for pair in range(first, last):
                    other = key[pair]
                    score = zero
                    for unit in range(width):
                        score += projected[token, stack, unit] * projected[other, stack, width + unit]
                    weights[pair, stack] = score
                largest = weights[first, stack]
                for pair in range(first + 1, last):
                    largest = max(largest, weights[pair, stack])
                total = zero
                for pair in range(first, last):
                    value = np.exp(weights[pair, stack] - largest)
                    weights[pair, stack] = value
                    total += value
                for unit in range(width):
                    mixed[token, stack, unit] = projected[token, stack, 3 * width + unit]
                for pair in range(first, last):
                    other = key[pair]
                    weight = weights[pair, stack] / total
                    weights[pair, stack] = weight
                    for unit in range(width):
                        mixed[token, stack, unit] += weight * projected[other, stack, 2 * width + unit]
        return mixed, weights

    @numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
    def backward(grad_hidden, projected, hidden, weights, pair_start, key):
        n_tokens = projected.shape[0]
        grad = np.zeros(projected.shape, dtype=projected.dtype)
        grad_weight = np.empty(key.shape[0], dtype=projected.dtype)
        grad_mixed = np.empty(width, dtype=projected.dtype)
        zero = projected.dtype.type(0)
        for token in range(n_tokens):
            first, last = pair_start[token], pair_start[token + 1]
            for stack in range(n_stacks):
                for unit in range(width):
                    out = hidden[token, stack, unit]
                    value = grad_hidden[token, stack, unit] * (1 - out * out)
                    grad_mixed[unit] = value
                    grad[token, stack, 3 * width + unit] = value
                if last - first == 1:
                    for unit in range(width):
                        grad[token, stack, 2 * width + unit] = grad_mixed[unit]
                    continue
                expected = zero
                for pair in range(first, last):
                    other = key[pair]
                    weight = weights[pair, stack]
                    dot = zero
                    for unit in range(width):
                        dot += grad_mixed[unit] * projected[other, stack, 2 * width + unit]
                        grad[other, stack, 2 * width + unit] += weight * grad_mixed[unit]
                    grad_weight[pair] = dot
                    expected += weight * dot
                for pair in range(first, last):
                    other = key[pair]
                    grad_score = weights[pair, stack] * (grad_weight[pair] - expected)
                    for unit in range(width):
                        grad[token, stack, unit] += grad_score * projected[other, stack, width + unit]
                        grad[other, stack, width + unit] += grad_score * projected[token, stack, unit]
        return grad

    return forward, backward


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


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def field_forward(states, coefficients, observer, own_token, eps):
    """Each observer's own-row velocity ``(M, 2)`` and the intermediates of :func:`field_backward`.

    ``states`` are the tokens' energy coordinates (its first four columns are read, so the network
    input serves), ``coefficients`` ``(E, 3, 16)``; the closed-form ``grad H`` per token and
    ``w = sum_j L_ij^T grad_j`` per observer give the rows.
    """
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
def field_backward(grad_velocity, states, coefficients, observer, own_token, eps, gradient, projected, w):
    """Gradients ``(E, 4)`` and ``(E, 3, 16)`` of the energy coordinates and the coefficients."""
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


@numba.njit(cache=True, nogil=True)
def token_features(states, goals, robot_geometry, noise, sigma, token, observer, n_robots, scales):
    """The network input ``(E, 5 + G)`` of every token, as :mod:`cilm_policy.observation` defines it.

    Columns: the observed state ``x_j - x_i`` (``[p_i - g_i, v_i]`` on the own token) plus
    ``sigma * noise``, times the state scale; the is-self flag; the robot's geometry features, times
    the geometry scale, on its own token only.

    Args:
        states: ``(M, 4)`` every robot of every sample; goals: ``(M, 2)``.
        robot_geometry: ``(M, G)`` geometry features seen from each robot.
        noise: ``(M n, 4)`` standard normal draws per (observer, robot); read only if ``sigma > 0``.
        sigma: Noise level, metres and m/s.
        token, observer: The :class:`~cilm_policy.attention.NeighbourGraph` lists.
        n_robots: Team size ``n``.
        scales: ``(4 + G,)`` the state scale, then the geometry scale.
    """
    n_tokens, n_geometry = token.shape[0], robot_geometry.shape[1]
    features = np.zeros((n_tokens, 5 + n_geometry), dtype=states.dtype)
    for e in range(n_tokens):
        m = observer[e]
        robot = m - m % n_robots + token[e] % n_robots
        for k in range(4):
            if robot == m:
                value = states[m, k] - goals[m, k] if k < 2 else states[m, k]
            else:
                value = states[robot, k] - states[m, k]
            if sigma > 0:
                value += sigma * noise[token[e], k]
            features[e, k] = value * scales[k]
        if robot == m:
            features[e, 4] = 1
            for c in range(n_geometry):
                features[e, 5 + c] = robot_geometry[m, c] * scales[4 + c]
    return features


@numba.njit(cache=True, nogil=True)
def token_features_backward(grad_features, token, observer, n_observers, n_robots, scales):
    """Gradients ``(M, 4)``, ``(M, 2)``, ``(M, G)`` of states, goals and robot geometry of
    :func:`token_features` (the noise is a constant)."""
    n_tokens = token.shape[0]
    n_geometry = grad_features.shape[1] - 5
    grad_states = np.zeros((n_observers, 4), dtype=grad_features.dtype)
    grad_goals = np.zeros((n_observers, 2), dtype=grad_features.dtype)
    grad_geometry = np.zeros((n_observers, n_geometry), dtype=grad_features.dtype)
    for e in range(n_tokens):
        m = observer[e]
        robot = m - m % n_robots + token[e] % n_robots
        for k in range(4):
            upstream = grad_features[e, k] * scales[k]
            grad_states[robot, k] += upstream
            if robot != m:
                grad_states[m, k] -= upstream
            elif k < 2:
                grad_goals[m, k] -= upstream
        if robot == m:
            for c in range(n_geometry):
                grad_geometry[m, c] += grad_features[e, 5 + c] * scales[4 + c]
    return grad_states, grad_goals, grad_geometry
