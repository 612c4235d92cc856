"""One control step of the ``fast`` LEMURS policy on CPU as a single autograd function.

The policy step (observe, three attention stacks, closed-form field) is about forty PyTorch
operations forward and twice as many backward, on tensors so small that the per-operation cost,
not the arithmetic, sets the speed of training. :class:`FastPolicyStep` runs the whole step as
numba kernels (:mod:`cilm_policy.kernels`) and a few matrix products batched over the stacks,
with no autograd graph inside, and writes the backward by hand: a rollout of ``K_e`` steps
records ``K_e`` graph nodes.

It computes what :meth:`LEMURSPolicy.actions <cilm_policy.modeling_lemurs.LEMURSPolicy.actions>`
computes through :func:`~cilm_policy.observation.observe`,
:class:`~cilm_policy.attention.FusedMaskedAttention` and
:func:`~cilm_policy.hamiltonian.own_field_velocity`; ``tests/test_policy_attention.py`` checks
the two, values and the gradients of states, goals, geometry and every parameter.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cilm_policy.attention import NeighbourGraph
from cilm_policy.hamiltonian import ENERGY_EPS
from cilm_policy.kernels import (
    attention_kernels,
    field_backward,
    field_forward,
    token_features,
    token_features_backward,
)
from cilm_policy.observation import neighbour_mask


@dataclass(frozen=True)
class FastStepSettings:
    """The constants of a policy step.

    Args:
        comm_radius_m: Neighbourhood radius, metres.
        k_nearest: Optional cap on the neighbourhood size, self included.
        sigma: Observation noise level, metres and m/s.
        n_stacks: Attention stacks ``G`` (energy, dissipation, interconnection).
        width: Hidden width ``w`` of each stack.
        scales: ``(4 + G_geo,)`` the energy-coordinate scale of the state, then of the geometry.
    """

    comm_radius_m: float
    k_nearest: int | None
    sigma: float
    n_stacks: int
    width: int
    scales: torch.Tensor


class FastPolicyStep(torch.autograd.Function):
    """Every robot's own-row velocity ``(B, n, 2)`` of the ``fast`` field (times the acceleration
    limit, its command).

    ``forward(states (B, n, 4), goals (B, n, 2), robot_geometry (B, n, G), noise (B, n, n, 4) or
    None, settings, W_1, b_1, ..., W_head, b_head)``, the parameters as
    :meth:`~cilm_policy.attention.FusedMaskedAttention.stacked_parameters` lists them. The noise is
    a constant: no gradient reaches it.
    """

    @staticmethod
    def forward(ctx, states, goals, robot_geometry, noise, settings, *parameters):
        batch, n = states.shape[:2]
        positions = states[..., :2]
        offsets = positions[:, None] - positions[:, :, None]
        mask = neighbour_mask(offsets, settings.comm_radius_m, settings.k_nearest)
        graph = NeighbourGraph.from_mask(mask)
        flat_states = states.detach().reshape(batch * n, -1).contiguous()
        flat_noise = flat_states.new_zeros(0, 4) if noise is None else noise.reshape(-1, 4).contiguous()
        features = token_features(
            flat_states.numpy(),
            goals.detach().reshape(batch * n, -1).contiguous().numpy(),
            robot_geometry.detach().reshape(batch * n, -1).contiguous().numpy(),
            flat_noise.numpy(),
            settings.sigma if noise is not None else 0.0,
            graph.token.numpy(),
            graph.observer.numpy(),
            n,
            settings.scales.numpy(),
        )
        *layers, head_weight, head_bias = (parameter.detach() for parameter in parameters)
        hidden = torch.from_numpy(features).expand(settings.n_stacks, -1, -1)
        layer_inputs, layer_states = [], []
        pairs, keys = graph.pair_start.numpy(), graph.key.numpy()
        attention_forward, _ = attention_kernels(settings.n_stacks, settings.width)
        # The products run stack-major (G, E, .), the kernels token-major (E, G, .).
        for weight, bias in zip(layers[::2], layers[1::2], strict=True):
            projected = torch.baddbmm(bias, hidden, weight).transpose(0, 1).contiguous()
            mixed, attention = attention_forward(projected.numpy(), pairs, keys)
            layer_inputs.append(hidden)
            hidden = torch.from_numpy(mixed).tanh_().transpose(0, 1)
            layer_states.append((projected, hidden, attention))
        coefficients = torch.baddbmm(head_bias, hidden, head_weight).transpose(0, 1).contiguous()
        velocity, *field_intermediates = field_forward(
            features, coefficients.numpy(), graph.observer.numpy(), graph.own_token.numpy(), ENERGY_EPS
        )
        ctx.save_for_backward(*parameters)
        ctx.graph, ctx.settings, ctx.n_robots = graph, settings, n
        ctx.features, ctx.coefficients, ctx.last_hidden = features, coefficients, hidden
        ctx.layer_inputs, ctx.layer_states = layer_inputs, layer_states
        ctx.field_intermediates = field_intermediates
        return torch.from_numpy(velocity).view(batch, n, 2)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_velocity):
        graph, settings = ctx.graph, ctx.settings
        *layers, head_weight, _ = ctx.saved_tensors
        observer, own_token = graph.observer.numpy(), graph.own_token.numpy()
        grad_energy_states, grad_coefficients = field_backward(
            grad_velocity.reshape(-1, 2).contiguous().numpy(),
            ctx.features,
            ctx.coefficients.numpy(),
            observer,
            own_token,
            ENERGY_EPS,
            *ctx.field_intermediates,
        )
        grad_coefficients = torch.from_numpy(grad_coefficients).transpose(0, 1)
        hidden = ctx.last_hidden
        grad_parameters = [hidden.transpose(1, 2) @ grad_coefficients, grad_coefficients.sum(1, keepdim=True)]
        grad_hidden = grad_coefficients @ head_weight.transpose(1, 2)
        pairs, keys = graph.pair_start.numpy(), graph.key.numpy()
        _, attention_backward = attention_kernels(settings.n_stacks, settings.width)
        for weight, layer_input, (projected, hidden, attention) in zip(
            reversed(layers[::2]), reversed(ctx.layer_inputs), reversed(ctx.layer_states), strict=True
        ):
            grad_projected = torch.from_numpy(
                attention_backward(
                    grad_hidden.transpose(0, 1).contiguous().numpy(),
                    projected.numpy(),
                    hidden.transpose(0, 1).numpy(),
                    attention,
                    pairs,
                    keys,
                )
            ).transpose(0, 1)
            grad_parameters[:0] = [
                layer_input.transpose(1, 2) @ grad_projected,
                grad_projected.sum(1, keepdim=True),
            ]
            grad_hidden = grad_projected @ weight.transpose(1, 2)
        # The first layer's input is shared by the stacks.
        grad_features = grad_hidden.sum(0)
        grad_features[:, :4] += torch.from_numpy(grad_energy_states)
        grad_states, grad_goals, grad_geometry = token_features_backward(
            grad_features.numpy(),
            graph.token.numpy(),
            observer,
            own_token.shape[0],
            ctx.n_robots,
            settings.scales.numpy(),
        )
        shape = grad_velocity.shape[:2]
        return (
            torch.from_numpy(grad_states).view(*shape, -1),
            torch.from_numpy(grad_goals).view(*shape, -1),
            torch.from_numpy(grad_geometry).view(*shape, -1),
            None,
            None,
            *grad_parameters,
        )
