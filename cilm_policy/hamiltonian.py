"""The port-Hamiltonian structure of LEMURS for one robot's neighbourhood.

For observer ``i`` with neighbour tokens ``j`` (``|N_i|`` of them, self included), each token has
energy coordinates ``s_ij`` in R^4 (its observed relative state, dimensionless) and coefficients
from the attention stacks:

- energy ``H_i = sum_j 1/2 s_ij^T M_ij s_ij`` with ``M_ij = C_ij C_ij^T + eps I`` (a 4 x 4 PSD
  block per token, so ``H_i >= 0``, and no weight ever pairs components of different robots);
- dissipation ``R_i = L_B L_B^T``, ``L_B`` stacking per-token blocks ``B_ij`` (4 x 4): symmetric
  PSD over ``i``'s tokens only, so ``R_ij = 0`` for any ``j`` outside ``N_i``;
- interconnection ``J_i = J_0 + A_i - A_i^T`` with ``J_0`` the canonical coupling
  ``[[0, I], [-I, 0]]`` of each token's position and velocity and ``A_i = L_P L_Q^T`` from
  per-token blocks ``P_ij, Q_ij`` (4 x 2).

The closed-loop field is ``xi_i = (J_i - R_i) grad H_i`` and robot ``i``'s command is the velocity
part of its own token's row. Writing ``L = [L_B, L_P, L_Q]`` (``4|N_i| x 8``), ``J_i - R_i = J_0 +
L Lambda L^T`` with the fixed ``Lambda = [[-I4, 0, 0], [0, 0, I2], [0, -I2, 0]]``, so the own row
needs only the own block ``L_ii`` and ``w_i = sum_j L_ij^T grad_j`` (8 numbers):
:func:`own_field_velocity` never forms a ``4|N| x 4|N|`` matrix. :func:`structure_matrices`
materialises ``H, R, J`` densely for checks.

Coefficients per token and stack, 16 numbers read as a 4 x 4 row-major block: ``C`` (energy),
``B`` (dissipation), ``[P | Q]`` (interconnection; columns 0-1 ``P``, 2-3 ``Q``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch

# Floor on the eigenvalues of every energy block M_ij, so H is strictly convex in each token.
ENERGY_EPS = 1e-3
COEFFICIENTS_PER_TOKEN = 16
_DIM = 4


@functools.cache
def _lambda(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The fixed ``8 x 8`` ``Lambda`` with ``J - R - J_0 = L Lambda L^T`` (cached: built once)."""
    lam = torch.zeros(8, 8, dtype=dtype, device=device)
    lam[:4, :4] = -torch.eye(4)
    lam[4:6, 6:8] = torch.eye(2)
    lam[6:8, 4:6] = -torch.eye(2)
    return lam


def token_energy(states: torch.Tensor, energy_coefficients: torch.Tensor) -> torch.Tensor:
    """Each token's term ``1/2 s^T (C C^T + eps I) s`` of its observer's energy.

    Args:
        states: ``(..., 4)`` energy coordinates.
        energy_coefficients: ``(..., 16)`` the ``C`` blocks.

    Returns:
        ``(...)``.
    """
    c = energy_coefficients.unflatten(-1, (_DIM, _DIM))
    projected = (states[..., None, :] @ c)[..., 0, :]
    return 0.5 * (projected.square().sum(-1) + ENERGY_EPS * states.square().sum(-1))


def energy_gradient(states: torch.Tensor, energy_coefficients: torch.Tensor) -> torch.Tensor:
    """``(C C^T + eps I) s``: the gradient of :func:`token_energy` holding the coefficients fixed.

    Args:
        states: ``(E, 4)``.
        energy_coefficients: ``(E, 16)``.

    Returns:
        ``(E, 4)``.
    """
    c = energy_coefficients.view(-1, _DIM, _DIM)
    projected = torch.bmm(states[:, None, :], c)
    return torch.baddbmm(states[:, :, None], c, projected.transpose(1, 2), beta=ENERGY_EPS)[..., 0]


def own_field_velocity(
    gradient: torch.Tensor,
    port_coefficients: torch.Tensor,
    observer: torch.Tensor,
    own_token: torch.Tensor,
) -> torch.Tensor:
    """Velocity part of every observer's own row of ``(J_i - R_i) grad H_i``.

    Args:
        gradient: ``(E, 4)`` ``grad_{s_ij} H_i`` of every token.
        port_coefficients: ``(E, 2, 16)`` the dissipation and interconnection coefficients.
        observer: ``(E,)`` the observer of each token, in ``0..M-1``.
        own_token: ``(M,)`` each observer's own token.

    Returns:
        ``(M, 2)``.
    """
    n_tokens, n_observers = gradient.shape[0], own_token.shape[0]
    # L_ij as (E, 4, 8): rows are the token's components, columns [B | P | Q].
    blocks = port_coefficients.view(n_tokens, 2, _DIM, _DIM).transpose(1, 2).reshape(n_tokens, _DIM, 8)
    contributions = torch.bmm(gradient[:, None, :], blocks)[:, 0]
    w = gradient.new_zeros(n_observers, 8).index_add(0, observer, contributions)
    weights = w @ _lambda(w.dtype, w.device).T
    own_blocks = blocks.index_select(0, own_token)[:, 2:]
    return torch.bmm(own_blocks, weights[:, :, None])[..., 0] - gradient.index_select(0, own_token)[:, :2]


@dataclass
class PortHamiltonian:
    """The materialised structure of every observer, for checks (``T`` token slots, ``D = 4 T``).

    Args:
        energy: ``(B, n)`` ``H_i``.
        gradient: ``(B, n, D)`` ``grad H_i`` stacked token by token (zero for non-neighbours).
        interconnection: ``(B, n, D, D)`` ``J_i``.
        dissipation: ``(B, n, D, D)`` ``R_i``.
        field: ``(B, n, D)`` ``(J_i - R_i) grad H_i``.
    """

    energy: torch.Tensor
    gradient: torch.Tensor
    interconnection: torch.Tensor
    dissipation: torch.Tensor
    field: torch.Tensor


def structure_matrices(
    states: torch.Tensor, gradient: torch.Tensor, coefficients: torch.Tensor, mask: torch.Tensor
) -> PortHamiltonian:
    """Build ``H_i``, ``J_i`` and ``R_i`` as dense matrices over ``T`` token slots per observer.

    Slots outside the neighbourhood get no blocks: zero rows and columns in ``J_i`` and ``R_i``.

    Args:
        states: ``(B, n, T, 4)`` energy coordinates (zero off the mask).
        gradient: ``(B, n, T, 4)`` the energy gradient the policy uses.
        coefficients: ``(B, n, T, 3, 16)`` energy, dissipation and interconnection coefficients.
        mask: bool ``(B, n, T)`` token membership.
    """
    batch, n, tokens = states.shape[:3]
    dim = _DIM * tokens
    keep = mask[..., None, None].to(states.dtype)
    coefficients = coefficients * keep
    blocks = coefficients[..., 1:, :].unflatten(-1, (_DIM, _DIM))
    l_b = blocks[..., 0, :, :].reshape(batch, n, dim, _DIM)
    l_p = blocks[..., 1, :, :2].reshape(batch, n, dim, 2)
    l_q = blocks[..., 1, :, 2:].reshape(batch, n, dim, 2)
    dissipation = l_b @ l_b.transpose(-1, -2)
    skew = l_p @ l_q.transpose(-1, -2)
    canonical_block = torch.zeros(_DIM, _DIM, dtype=states.dtype, device=states.device)
    canonical_block[:2, 2:] = torch.eye(2)
    canonical_block[2:, :2] = -torch.eye(2)
    slots = torch.diag_embed(mask.to(states.dtype))
    canonical = torch.einsum("bnij,kl->bnikjl", slots, canonical_block).reshape(batch, n, dim, dim)
    interconnection = canonical + skew - skew.transpose(-1, -2)
    flat_gradient = (gradient * mask[..., None]).reshape(batch, n, dim)
    field = ((interconnection - dissipation) @ flat_gradient[..., None])[..., 0]
    return PortHamiltonian(
        energy=(token_energy(states, coefficients[..., 0, :]) * mask).sum(-1),
        gradient=flat_gradient,
        interconnection=interconnection,
        dissipation=dissipation,
        field=field,
    )
