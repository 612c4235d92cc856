"""Robot i's egocentric observation ``y_i = h_i(x)`` estimated from the global state (paper Sec. III-B).

For every observer ``i`` the tokens are all ``n`` robots, with a mask that keeps the neighbours:

- neighbours ``N_i``: robots within ``comm_radius_m`` of ``p_i`` (true positions), self always
  included, optionally only the ``k_nearest`` closest (``k`` counts the robot itself);
- token ``j != i``: ``x_j - x_i = [dp, dv]``; token ``i``: ``[p_i - g_i, v_i]``;
- passage geometry relative to robot ``i`` on its own token (absent when ``E = 0``);
- an is-self flag;
- Gaussian noise ``N(0, sigma^2 I)`` on the 4 state features, drawn independently per observer,
  token and call (a ``(B, n, n, 4)`` draw), so that moving one robot never changes the noise of
  other pairs.

States stay in physical units (metres, m/s); the network scales them by fixed constants.
Tokens of robots outside ``N_i`` are zeroed so nothing downstream can depend on them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cilm_data.schema import GEOMETRY_NAMES

_PASSAGE = GEOMETRY_NAMES["passage"]
# Passage geometry as seen from a robot: the gap centre relative to the robot, then the sizes.
_CENTRE = [_PASSAGE.index("gap_centre_x_m"), _PASSAGE.index("wall_y_m")]
_SIZES = [_PASSAGE.index("gap_width_m"), _PASSAGE.index("wall_thickness_m")]


def geometry_feature_dim(geometry_dim: int) -> int:
    """Number of per-robot geometry features for ``geometry_dim`` scenario values (0 or passage's 4)."""
    if geometry_dim not in (0, len(_PASSAGE)):
        raise ValueError(
            f"environment state has {geometry_dim} values; LEMURS knows navigation (0) and passage "
            f"({len(_PASSAGE)}: {', '.join(_PASSAGE)})"
        )
    return geometry_dim


@dataclass
class Observation:
    """Every robot's observation of its neighbourhood.

    Args:
        state: ``(B, n, n, 4)`` observed relative states, physical units: ``state[b, i, j]`` is
            robot ``i``'s (noisy) view of robot ``j`` (``[p_i - g_i, v_i]`` on the diagonal); zero
            outside the neighbourhood.
        geometry: ``(B, n, G)`` scenario features relative to each robot (``G = 0`` for navigation).
        mask: bool ``(B, n, n)``, ``mask[b, i, j]`` is ``j in N_i``; the diagonal is always true.
    """

    state: torch.Tensor
    geometry: torch.Tensor
    mask: torch.Tensor


def neighbour_mask(offsets: torch.Tensor, comm_radius_m: float, k_nearest: int | None = None) -> torch.Tensor:
    """Which robots each robot observes.

    Args:
        offsets: ``(B, n, n, 2)`` true relative positions ``p_j - p_i``, metres.
        comm_radius_m: Robots at most this far apart observe each other, metres.
        k_nearest: Keep at most this many robots per observer, counting itself (``None``: all).

    Returns:
        bool ``(B, n, n)``; ``[b, i, j]`` is whether ``i`` observes ``j``; the diagonal is true.
    """
    n = offsets.shape[-2]
    eye = torch.eye(n, dtype=torch.bool, device=offsets.device)
    distance_sq = offsets.detach().square().sum(-1)
    mask = (distance_sq <= comm_radius_m**2) | eye
    if k_nearest is not None and k_nearest < n:
        # The observer itself has distance 0 and wins every tie, so it is always among the k kept.
        ranked = torch.where(mask, distance_sq, torch.inf).masked_fill(eye, -1.0)
        nearest = ranked.topk(k_nearest, dim=-1, largest=False).indices
        mask = mask & torch.zeros_like(mask).scatter_(-1, nearest, True)
    return mask


def passage_features(geometry: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
    """Passage geometry seen from each robot: ``[gap_x - px, wall_y - py, gap_width, wall_thickness]``.

    Args:
        geometry: ``(B, 4)`` in the order of ``schema.GEOMETRY_NAMES["passage"]``, metres.
        positions: ``(B, n, 2)`` metres.

    Returns:
        ``(B, n, 4)`` metres.
    """
    centre = geometry[:, None, _CENTRE] - positions
    sizes = geometry[:, None, _SIZES].expand(-1, positions.shape[1], -1)
    return torch.cat([centre, sizes], dim=-1)


def observe(
    states: torch.Tensor,
    goals: torch.Tensor,
    geometry: torch.Tensor,
    comm_radius_m: float,
    k_nearest: int | None = None,
    sigma: float = 0.0,
    generator: torch.Generator | None = None,
) -> Observation:
    """Estimate every robot's egocentric observation from the global state.

    Differentiable with respect to ``states`` (the neighbour mask is not: it is a hard 0/1 set).

    Args:
        states: ``(B, n, 4)`` ``[px, py, vx, vy]``, metres and m/s.
        goals: ``(B, n, 2)`` goal positions, metres.
        geometry: ``(B, E)`` scenario geometry (``E = 0`` for navigation).
        comm_radius_m: Neighbourhood radius, metres.
        k_nearest: Optional cap on the neighbourhood size, self included.
        sigma: Noise standard deviation on the state features (metres and m/s); 0 is exact.
        generator: Source of the noise; the global generator when ``None``.

    Returns:
        The :class:`Observation`.
    """
    n = states.shape[-2]
    relative = states[..., None, :, :] - states[..., :, None, :]
    mask = neighbour_mask(relative[..., :2], comm_radius_m, k_nearest)
    eye = torch.eye(n, dtype=states.dtype, device=states.device)[:, :, None]
    own = torch.cat([states[..., :2] - goals, states[..., 2:]], dim=-1)
    # x_j - x_i is zero on the diagonal, where the robot's own state relative to its goal goes.
    relative = relative + eye * own[..., :, None, :]
    if sigma > 0:
        relative = relative + sigma * standard_noise(states, generator)
    relative = torch.where(mask[..., None], relative, 0.0)
    return Observation(state=relative, geometry=robot_geometry(geometry, states), mask=mask)


def standard_noise(states: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """One standard normal draw per observer, robot and state component: ``(B, n, n, 4)``.

    Args:
        states: ``(B, n, 4)``; gives the shape, dtype and device.
        generator: Source of the draw; the global generator when ``None``.
    """
    batch, n, dim = states.shape
    return torch.randn((batch, n, n, dim), generator=generator, dtype=states.dtype, device=states.device)


def robot_geometry(geometry: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
    """The scenario geometry ``(B, E)`` as each robot sees it: ``(B, n, G)``, ``G = 0`` if ``E = 0``."""
    if geometry_feature_dim(geometry.shape[-1]):
        return passage_features(geometry, states[..., :2])
    return states.new_zeros((*states.shape[:-1], 0))
