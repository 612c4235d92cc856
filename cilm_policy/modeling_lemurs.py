"""LEMURS, a distributed port-Hamiltonian policy with self-attention, as a LeRobot policy.

Per control step, for every robot ``i`` (all robots of all samples in one batched computation):

1. ``y_i = h_i(x)``: noisy relative states of the neighbours and own state relative to the goal
   (:mod:`cilm_policy.observation`), scaled to dimensionless energy coordinates ``s_ij``;
2. three fused masked-attention stacks over ``i``'s tokens give per-token coefficients
   (:mod:`cilm_policy.attention`);
3. the port-Hamiltonian field ``(J_i - R_i) grad H_i`` (:mod:`cilm_policy.hamiltonian`); the
   acceleration command ``u_i`` is the velocity part of the robot's own row, times the
   acceleration limit.

Only the neighbour tokens are computed (a flat list over all observers,
:class:`~cilm_policy.attention.NeighbourGraph`). With the ``fast`` energy gradient on CPU, steps
1-3 run as one compiled autograd function (:mod:`cilm_policy.fast_step`); elsewhere the same
computation runs as PyTorch operations, which the tests check against each other.

Training rolls this closed loop out through :func:`cilm_data.physics.step` for ``K_e`` steps
from a demonstrated state, without detaching anything, and minimises the squared state error
(the paper's Eq. 6 per valid step and per state component, padded frames masked out).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from cilm_data.lerobot_io import read_info
from cilm_data.physics import Physics, step
from cilm_data.schema import OBS_ENV, OBS_GOAL, OBS_STATE, PAD_SUFFIX, SIDECAR_DATASET, STATE_DIM
from cilm_policy.attention import FusedMaskedAttention, NeighbourGraph
from cilm_policy.configuration_lemurs import LEMURSConfig
from cilm_policy.curriculum import AdaptiveState
from cilm_policy.fast_step import FastPolicyStep, FastStepSettings
from cilm_policy.hamiltonian import (
    COEFFICIENTS_PER_TOKEN,
    PortHamiltonian,
    energy_gradient,
    own_field_velocity,
    structure_matrices,
    token_energy,
)
from cilm_policy.observation import (
    Observation,
    geometry_feature_dim,
    observe,
    robot_geometry,
    standard_noise,
)

# Energy, dissipation and interconnection stacks, in this order along the module axis.
_N_STACKS = 3


class LEMURSPolicy(PreTrainedPolicy):
    """The LEMURS policy (see the module docstring).

    Args:
        config: The policy configuration; ``input_features``/``output_features`` describe a cilm
            dataset (``lerobot-train`` fills them in).
        dataset_stats: Ignored (normalisation is the identity); accepted because LeRobot passes it.
        dataset_meta: The training dataset's ``LeRobotDatasetMetadata``; its ``meta/cilm.json``
            supplies the robot model, and its episodes bound ``k_max``.
    """

    config_class = LEMURSConfig
    name = "lemurs"

    def __init__(
        self,
        config: LEMURSConfig,
        dataset_stats: dict[str, dict[str, Tensor]] | None = None,
        dataset_meta: Any | None = None,
        **kwargs: Any,
    ):
        super().__init__(config)
        config.validate_features()
        self.config: LEMURSConfig = config
        if dataset_meta is not None:
            episodes = dataset_meta.episodes
            _check_dataset(config, Path(dataset_meta.root), [] if episodes is None else episodes["length"])
        if config.physics is None:
            config.physics = Physics().to_dict()
        self.physics = Physics.from_dict(config.physics)
        self.scheduler = config.scheduler()
        self.geometry_dim = config.geometry_dim
        geometry_features = geometry_feature_dim(self.geometry_dim)
        self.network = FusedMaskedAttention(
            n_modules=_N_STACKS,
            in_features=STATE_DIM + 1 + geometry_features,
            width=config.attention_width,
            depth=config.attention_depth,
            out_features=COEFFICIENTS_PER_TOKEN,
        )
        length, speed = config.comm_radius_m, self.physics.max_speed_mps
        self.register_buffer(
            "state_scale", torch.tensor([1 / length, 1 / length, 1 / speed, 1 / speed]), persistent=False
        )
        self.register_buffer("geometry_scale", torch.full((geometry_features,), 1 / length), persistent=False)
        self.register_buffer("curriculum_step", torch.zeros((), dtype=torch.int64))
        if config.curriculum == "adaptive":
            initial = self.scheduler.initial()
            self.register_buffer("curriculum_horizon", torch.tensor(initial.horizon, dtype=torch.int64))
            self.register_buffer("curriculum_stale", torch.tensor(initial.stale, dtype=torch.int64))
            self.register_buffer("curriculum_best", torch.tensor(initial.best, dtype=torch.float64))
        self.reset()

    # LeRobot interface.

    def get_optim_params(self) -> Any:
        return self.parameters()

    def reset(self) -> None:
        """Nothing to clear: the policy is memoryless."""

    def update(self) -> None:
        """Advance the curriculum by one optimiser step (``lerobot-train`` calls it after each)."""
        self.curriculum_step += 1

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Training loss on a batch of LeRobot windows.

        Args:
            batch: ``observation.state`` ``(B, H+1, n, 4)`` with ``H >= K_e``;
                ``observation.goal`` ``(B, H+1, n, 2)`` or ``(B, n, 2)``; optional
                ``observation.environment_state`` ``(B, H+1, E)`` or ``(B, E)``; optional
                ``observation.state_is_pad`` ``(B, H+1)``.

        Returns:
            The loss and ``{"horizon", "loss_pos", "loss_vel"}``.
        """
        states = batch[OBS_STATE]
        if states.dim() != 4:
            raise ValueError(
                f"{OBS_STATE} must be a window (B, H+1, n, 4) in training, got {tuple(states.shape)}; "
                "request windows with the config's observation_delta_indices"
            )
        horizon = self.current_horizon
        if states.shape[1] < horizon + 1:
            raise ValueError(
                f"the current horizon K_e={horizon} needs windows of {horizon + 1} frames, got "
                f"{states.shape[1]}; request observation_delta_indices from this config"
            )
        goals = batch[OBS_GOAL]
        goals = goals[:, 0] if goals.dim() == 4 else goals
        geometry = batch.get(OBS_ENV)
        if geometry is not None and geometry.dim() == 3:
            geometry = geometry[:, 0]
        pad = batch.get(OBS_STATE + PAD_SUFFIX)
        return self.loss_on_window(
            states[:, : horizon + 1],
            goals,
            geometry,
            horizon,
            pad=pad[:, : horizon + 1] if pad is not None else None,
        )

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """Accelerations for the current states, at the config's noise level.

        Args:
            batch: ``observation.state`` ``(n, 4)`` or ``(B, n, 4)``, ``observation.goal``
                ``(n, 2)`` or ``(B, n, 2)``, and for the passage ``observation.environment_state``
                ``(E,)`` or ``(B, E)``.

        Returns:
            ``(n, 2)`` or ``(B, n, 2)`` accelerations, m/s^2.
        """
        states = batch[OBS_STATE]
        if states.dim() == 2:
            single = {
                key: value[None] for key, value in batch.items() if key in (OBS_STATE, OBS_GOAL, OBS_ENV)
            }
            return self.select_action(single)[0]
        return self.actions(states, batch[OBS_GOAL], batch.get(OBS_ENV))

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """One-step chunks ``(B, 1, n, 2)`` (the policy acts on the current observation only)."""
        actions = self.select_action(batch)
        return (actions[None] if actions.dim() == 2 else actions)[:, None]

    # Curriculum.

    @property
    def current_horizon(self) -> int:
        """``K_e`` now, rollout steps."""
        return self.horizon_for_step()

    def horizon_for_step(self, step: int | None = None) -> int:
        """``K_e`` at optimiser step ``step`` (default: the current one); ``adaptive`` ignores it."""
        if self.config.curriculum == "adaptive":
            return int(self.curriculum_horizon)
        return self.scheduler.horizon(int(self.curriculum_step) if step is None else step)

    def observe_validation_loss(self, value: float) -> None:
        """Report a validation loss to the ``adaptive`` schedule (a no-op for the others)."""
        if self.config.curriculum != "adaptive":
            return
        state = AdaptiveState(
            horizon=int(self.curriculum_horizon),
            best=float(self.curriculum_best),
            stale=int(self.curriculum_stale),
        )
        state = self.scheduler.observe(state, float(value))
        self.curriculum_horizon.fill_(state.horizon)
        self.curriculum_best.fill_(state.best)
        self.curriculum_stale.fill_(state.stale)

    # The model.

    def observe(
        self,
        states: Tensor,
        goals: Tensor,
        geometry: Tensor | None = None,
        sigma: float | None = None,
        generator: torch.Generator | None = None,
    ) -> Observation:
        """Every robot's observation ``h_i(x)`` under this policy's neighbourhood and noise settings.

        Args:
            states: ``(B, n, 4)``; goals: ``(B, n, 2)``; geometry: ``(B, E)`` or ``None``.
            sigma: Noise level; the config's ``obs_noise_sigma`` when ``None``.
            generator: Source of the noise.
        """
        geometry = self._check_geometry(states, geometry)
        return observe(
            states,
            goals,
            geometry,
            comm_radius_m=self.config.comm_radius_m,
            k_nearest=self.config.k_nearest,
            sigma=self.config.obs_noise_sigma if sigma is None else sigma,
            generator=generator,
        )

    def energy_states(self, observation: Observation) -> Tensor:
        """Dimensionless energy coordinates ``s_ij`` ``(B, n, n, 4)`` of an observation."""
        return observation.state * self.state_scale

    def token_coefficients(
        self,
        token_states: Tensor,
        observation: Observation,
        graph: NeighbourGraph,
    ) -> Tensor:
        """Per-token coefficients ``(E, 3, 16)`` (energy, dissipation, interconnection stacks).

        Args:
            token_states: ``(E, 4)`` energy coordinates of the graph's tokens (the network input's
                state part).
            observation: Supplies the geometry features.
            graph: The tokens of every observer (``NeighbourGraph.from_mask(observation.mask)``).
        """
        own = torch.zeros_like(token_states[:, :1]).index_fill_(0, graph.own_token, 1.0)
        parts = [token_states, own]
        if observation.geometry.shape[-1]:
            geometry = observation.geometry.reshape(-1, observation.geometry.shape[-1]) * self.geometry_scale
            parts.append(
                geometry.new_zeros(token_states.shape[0], geometry.shape[1]).index_add(
                    0, graph.own_token, geometry
                )
            )
        return self.network(torch.cat(parts, dim=1), graph)

    def energy_gradient(
        self, token_states: Tensor, observation: Observation, graph: NeighbourGraph
    ) -> tuple[Tensor, Tensor]:
        """``grad_s H_i`` ``(E, 4)`` as ``config.energy_gradient`` defines it, and the coefficients.

        ``"fast"``: ``M_ij s_ij`` with the coefficients held fixed. ``"exact"``: automatic
        differentiation of ``H`` through the attention too, keeping the graph when gradients are
        enabled (double backward in training).
        """
        if self.config.energy_gradient == "fast":
            coefficients = self.token_coefficients(token_states, observation, graph)
            return energy_gradient(token_states, coefficients[:, 0]), coefficients
        create_graph = torch.is_grad_enabled()
        with torch.enable_grad():
            if not token_states.requires_grad:
                token_states = token_states.detach().requires_grad_(True)
            coefficients = self.token_coefficients(token_states, observation, graph)
            total = token_energy(token_states, coefficients[:, 0]).sum()
            (gradient,) = torch.autograd.grad(total, token_states, create_graph=create_graph)
        return gradient, coefficients

    def structure(self, observation: Observation) -> PortHamiltonian:
        """The materialised ``H_i``, ``J_i``, ``R_i`` and field of every robot, for checks."""
        graph = NeighbourGraph.from_mask(observation.mask)
        states = self.energy_states(observation)
        token_states = states.reshape(-1, STATE_DIM).index_select(0, graph.token)
        gradient, coefficients = self.energy_gradient(token_states, observation, graph)
        dense_gradient = torch.zeros_like(states).reshape(-1, STATE_DIM).index_copy(0, graph.token, gradient)
        dense_coefficients = coefficients.new_zeros(states.shape[:3].numel(), *coefficients.shape[1:])
        dense_coefficients = dense_coefficients.index_copy(0, graph.token, coefficients)
        return structure_matrices(
            states,
            dense_gradient.view(states.shape),
            dense_coefficients.view(*states.shape[:3], *coefficients.shape[1:]),
            observation.mask,
        )

    def actions(
        self,
        states: Tensor,
        goals: Tensor,
        geometry: Tensor | None = None,
        sigma: float | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """One control step: every robot's acceleration command from its own observation.

        Args:
            states: ``(B, n, 4)`` metres and m/s; goals: ``(B, n, 2)``; geometry: ``(B, E)``.
            sigma: Observation noise level; the config's when ``None``.
            generator: Source of the noise.

        Returns:
            ``(B, n, 2)`` accelerations, m/s^2 (before the robot model's clamp).
        """
        if self.config.energy_gradient == "fast" and states.device.type == "cpu":
            return self.physics.accel_limit_mps2 * self._fast_step(states, goals, geometry, sigma, generator)
        observation = self.observe(states, goals, geometry, sigma, generator)
        graph = NeighbourGraph.from_mask(observation.mask)
        token_states = self.energy_states(observation).reshape(-1, STATE_DIM).index_select(0, graph.token)
        gradient, coefficients = self.energy_gradient(token_states, observation, graph)
        velocity = own_field_velocity(gradient, coefficients[:, 1:], graph.observer, graph.own_token)
        return self.physics.accel_limit_mps2 * velocity.view(states.shape[:-1] + (2,))

    def _fast_step(
        self,
        states: Tensor,
        goals: Tensor,
        geometry: Tensor | None,
        sigma: float | None,
        generator: torch.Generator | None,
    ) -> Tensor:
        """:meth:`actions`' velocity ``(B, n, 2)`` through the compiled :class:`FastPolicyStep`."""
        sigma = self.config.obs_noise_sigma if sigma is None else sigma
        settings = FastStepSettings(
            comm_radius_m=self.config.comm_radius_m,
            k_nearest=self.config.k_nearest,
            sigma=sigma,
            n_stacks=self.network.n_modules,
            width=self.network.width,
            scales=torch.cat([self.state_scale, self.geometry_scale]).to(states.dtype),
        )
        noise = standard_noise(states, generator) if sigma > 0 else None
        seen_geometry = robot_geometry(self._check_geometry(states, geometry), states)
        return FastPolicyStep.apply(
            states, goals, seen_geometry, noise, settings, *self.network.stacked_parameters()
        )

    def rollout(
        self,
        initial_states: Tensor,
        goals: Tensor,
        geometry: Tensor | None,
        steps: int,
        sigma: float | None = None,
        generator: torch.Generator | None = None,
        grad: bool = False,
    ) -> Tensor:
        """Roll the closed loop out through the robot model.

        Args:
            initial_states: ``(B, n, 4)``; goals: ``(B, n, 2)``; geometry: ``(B, E)`` or ``None``.
            steps: Number of control steps.
            sigma: Observation noise level; the config's when ``None``.
            generator: Source of the noise.
            grad: Keep the autograd graph (for training through the rollout).

        Returns:
            ``(B, steps + 1, n, 4)`` states, starting with ``initial_states``.
        """
        with torch.set_grad_enabled(grad):
            return self._rollout(initial_states, goals, geometry, steps, sigma, generator)

    def _rollout(
        self,
        states: Tensor,
        goals: Tensor,
        geometry: Tensor | None,
        steps: int,
        sigma: float | None,
        generator: torch.Generator | None,
    ) -> Tensor:
        trajectory = [states]
        with self.network.reuse_weights():
            for _ in range(steps):
                states = step(states, self.actions(states, goals, geometry, sigma, generator), self.physics)
                trajectory.append(states)
        return torch.stack(trajectory, dim=1)

    def loss_on_window(
        self,
        states: Tensor,
        goals: Tensor,
        geometry: Tensor | None,
        horizon: int,
        pad: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, dict[str, float]]:
        """The imitation loss of a ``horizon``-step rollout from each window's first state.

        ``sum_{valid k in 1..K_e, robots, components} (x_k - xbar_k)^2 / (valid steps * 4 n)`` per
        window, averaged over the windows with at least one valid step; the rollout uses the
        config's noise level and keeps the graph when gradients are enabled.

        Args:
            states: ``(B, K+1, n, 4)`` demonstrated windows, ``K >= horizon``.
            goals: ``(B, n, 2)``; geometry: ``(B, E)`` or ``None``.
            horizon: Rollout steps ``K_e``.
            pad: Optional bool ``(B, K+1)``, true at padded frames (excluded from loss and count).
            generator: Source of the observation noise.

        Returns:
            The loss and ``{"horizon", "loss_pos", "loss_vel"}`` (the two parts sum to the loss).
        """
        if not 1 <= horizon < states.shape[1]:
            raise ValueError(f"horizon must be in 1..{states.shape[1] - 1} for these windows, got {horizon}")
        predicted = self._rollout(states[:, 0], goals, geometry, horizon, None, generator)[:, 1:]
        target = states[:, 1 : horizon + 1]
        error = (predicted - target).square().sum(dim=2)
        valid = (
            torch.ones(target.shape[:2], dtype=torch.bool, device=target.device)
            if pad is None
            else ~pad[:, 1 : horizon + 1].bool()
        )
        error = torch.where(valid[..., None], error, 0.0).sum(dim=1)
        count = valid.sum(dim=1)
        used = count > 0
        weight = used / (count.clamp_min(1) * STATE_DIM * states.shape[2] * used.sum().clamp_min(1))
        parts = (error * weight[:, None].to(error.dtype)).sum(dim=0)
        loss_pos, loss_vel = parts[:2].sum(), parts[2:].sum()
        loss = loss_pos + loss_vel
        return loss, {"horizon": horizon, "loss_pos": loss_pos.item(), "loss_vel": loss_vel.item()}

    def _check_geometry(self, states: Tensor, geometry: Tensor | None) -> Tensor:
        if geometry is None:
            geometry = states.new_zeros((states.shape[0], 0))
        if geometry.shape[-1] != self.geometry_dim:
            raise ValueError(
                f"this policy was built for {self.geometry_dim} environment values ({OBS_ENV}), got "
                f"{geometry.shape[-1]}; pass the scenario geometry it was trained with"
            )
        return geometry


def _check_dataset(config: LEMURSConfig, root: Path, episode_lengths: Any) -> None:
    """Take the robot model from a cilm dataset's sidecar, and check that the config fits the data."""
    if config.physics is None or (root / SIDECAR_DATASET).exists():
        info = read_info(root)
        if config.physics is not None:
            differing = Physics.from_dict(config.physics).mismatch(info.physics)
            if differing:
                raise ValueError(
                    f"policy.physics differs from the dataset's robot model ({root / SIDECAR_DATASET}) in "
                    f"{', '.join(differing)}; leave policy.physics unset to take the dataset's"
                )
        config.physics = info.physics.to_dict()
    shortest = min((int(length) for length in episode_lengths), default=config.max_horizon + 1) - 1
    if config.max_horizon > shortest:
        raise ValueError(
            f"the curriculum reaches a horizon of {config.max_horizon} steps but the shortest episode of "
            f"{root} has K={shortest}; set policy.k_max (or policy.fixed_horizon) <= {shortest}"
        )
