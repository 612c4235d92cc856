"""Configuration of the LEMURS policy, registered with LeRobot as policy type ``lemurs``."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.configs.types import FeatureType
from lerobot.optim import AdamConfig

from cilm_data.physics import Physics
from cilm_data.schema import ACTION, ACTION_DIM, GOAL_DIM, OBS_ENV, OBS_GOAL, OBS_STATE, STATE_DIM
from cilm_policy.curriculum import Adaptive, BabySteps, Fixed
from cilm_policy.observation import geometry_feature_dim

CURRICULA = ("baby_steps", "fixed", "adaptive")
ENERGY_GRADIENTS = ("fast", "exact")


@PreTrainedConfig.register_subclass("lemurs")
@dataclass
class LEMURSConfig(PreTrainedConfig):
    """Configuration of :class:`~cilm_policy.modeling_lemurs.LEMURSPolicy`.

    The policy is distributed: robot ``i``'s acceleration depends only on its own noisy view of the
    robots within ``comm_radius_m``. It is trained by rolling it out through the robot model for
    ``K_e`` steps from a demonstrated state and matching the demonstration (the paper's Eq. 6),
    with ``K_e`` set by a curriculum. States, goals and actions stay in physical units (metres,
    m/s, m/s^2): LeRobot's normalisation is the identity and the network scales by fixed constants.

    Args:
        comm_radius_m: Robots at most this far apart observe each other, metres. Also the
            network's length scale.
        k_nearest: Observe at most this many robots, counting oneself (``None``: no limit).
        obs_noise_sigma: Standard deviation of the Gaussian noise on observed states (metres and
            m/s), in training and, unless overridden, in ``select_action`` and rollouts.
        attention_width: Hidden width of the attention layers.
        attention_depth: Number of attention layers.
        energy_gradient: How ``grad H`` is computed: ``"fast"`` in closed form with the attention
            coefficients held fixed (partial derivative), or ``"exact"`` by automatic
            differentiation through the attention too (the original double-backward formulation).
        physics: The robot model, as ``cilm_data.physics.Physics.to_dict()``. Left ``None`` it is
            read from the dataset's ``meta/cilm.json`` when the policy is built for training (a
            policy built without a dataset uses ``Physics()``); if set, it must match the dataset.
        curriculum: Horizon schedule: ``"baby_steps"`` (``K_e = min(k_max, k_start + c_k *
            floor(step / c_n))``), ``"fixed"`` (``fixed_horizon``) or ``"adaptive"`` (grow by
            ``c_k`` when the validation loss passed to ``observe_validation_loss`` plateaus).
        k_start: Initial horizon, rollout steps.
        c_k: Horizon increment, rollout steps.
        c_n: Optimiser steps between increments (``baby_steps``).
        k_max: Largest horizon, rollout steps; at most the episodes' ``K`` (frames - 1). LeRobot is
            asked for windows of ``k_max + 1`` frames (``fixed_horizon + 1`` for ``fixed``).
        fixed_horizon: Horizon of the ``fixed`` schedule, rollout steps.
        adaptive_patience: Validation losses without improvement before ``adaptive`` advances.
        adaptive_min_improvement: Relative decrease of the validation loss that counts as an
            improvement for ``adaptive``.
        optimizer_lr: Adam learning rate.
        optimizer_weight_decay: Adam weight decay.
        optimizer_grad_clip_norm: Gradient-norm clipping threshold (``<= 0``: none).
        normalization_mapping: LeRobot normalisation per feature type; must stay ``IDENTITY`` for
            STATE, ENV and ACTION because the policy rolls out the physics in physical units.

    The paper trains with batches of 100 windows (``lerobot-train --batch_size=100``). On CPU, train
    with one thread (``OMP_NUM_THREADS=1``): the policy is thousands of tiny operations, and a
    second thread only adds contention (``lerobot-train`` on 2 busy cores ran ~100x slower).
    """

    # Observation model h_i.
    comm_radius_m: float = 1.0
    k_nearest: int | None = None
    obs_noise_sigma: float = 0.0

    # Network.
    attention_width: int = 8
    attention_depth: int = 3
    energy_gradient: str = "fast"

    # Robot model.
    physics: dict[str, float] | None = None

    # Curriculum on the rollout horizon K_e.
    curriculum: str = "baby_steps"
    k_start: int = 5
    c_k: int = 1
    c_n: int = 150
    k_max: int = 40
    fixed_horizon: int = 5
    adaptive_patience: int = 3
    adaptive_min_improvement: float = 0.01

    # Optimiser.
    optimizer_lr: float = 0.005
    optimizer_weight_decay: float = 0.0
    optimizer_grad_clip_norm: float = 10.0

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "STATE": NormalizationMode.IDENTITY,
            "ENV": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.comm_radius_m > 0:
            raise ValueError(f"comm_radius_m must be > 0 metres, got {self.comm_radius_m}")
        if self.k_nearest is not None and self.k_nearest < 1:
            raise ValueError(
                f"k_nearest must be >= 1 (it counts the robot itself) or None, got {self.k_nearest}"
            )
        if not self.obs_noise_sigma >= 0:
            raise ValueError(f"obs_noise_sigma must be >= 0, got {self.obs_noise_sigma}")
        if self.attention_width < 1 or self.attention_depth < 1:
            raise ValueError(
                f"attention_width and attention_depth must be >= 1, got {self.attention_width} and "
                f"{self.attention_depth}"
            )
        if self.energy_gradient not in ENERGY_GRADIENTS:
            raise ValueError(
                f"energy_gradient must be one of {', '.join(ENERGY_GRADIENTS)}, got {self.energy_gradient!r}"
            )
        if self.curriculum not in CURRICULA:
            raise ValueError(f"curriculum must be one of {', '.join(CURRICULA)}, got {self.curriculum!r}")
        self.scheduler()
        if self.physics is not None:
            self.physics = Physics.from_dict(self.physics).to_dict()
        if self.n_obs_steps != 1:
            raise ValueError(
                f"LEMURS observes one step at a time: n_obs_steps must be 1, got {self.n_obs_steps}"
            )
        for kind in ("STATE", "ENV", "ACTION"):
            if (
                self.normalization_mapping.get(kind, NormalizationMode.IDENTITY)
                is not NormalizationMode.IDENTITY
            ):
                raise ValueError(
                    f"normalization_mapping[{kind!r}] must be IDENTITY: LEMURS rolls out the robot model "
                    "in physical units and scales inside the network"
                )

    def scheduler(self) -> BabySteps | Fixed | Adaptive:
        """The horizon schedule these settings describe (raises ``ValueError`` if inconsistent)."""
        if self.curriculum == "baby_steps":
            return BabySteps(k_start=self.k_start, c_k=self.c_k, c_n=self.c_n, k_max=self.k_max)
        if self.curriculum == "fixed":
            return Fixed(k=self.fixed_horizon)
        return Adaptive(
            k_start=self.k_start,
            c_k=self.c_k,
            k_max=self.k_max,
            patience=self.adaptive_patience,
            min_improvement=self.adaptive_min_improvement,
        )

    @property
    def max_horizon(self) -> int:
        """The longest horizon the schedule can reach, rollout steps."""
        return self.fixed_horizon if self.curriculum == "fixed" else self.k_max

    @property
    def n_robots(self) -> int:
        """Team size of the training data (the policy itself runs on any team size)."""
        return self.input_features[OBS_STATE].shape[0]

    @property
    def geometry_dim(self) -> int:
        """Number of scenario geometry values ``E`` (0 without ``observation.environment_state``)."""
        feature = (self.input_features or {}).get(OBS_ENV)
        return feature.shape[0] if feature is not None else 0

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        """Check that the features are a cilm team dataset's: states, goals, accelerations."""
        inputs = self.input_features or {}
        outputs = self.output_features or {}
        fix = "; build the policy from a cilm dataset (cilm-generate or cilm-video2dataset)"
        if OBS_STATE not in inputs or OBS_GOAL not in inputs:
            raise ValueError(
                f"LEMURS needs input features {OBS_STATE} and {OBS_GOAL}, got {sorted(inputs)}{fix}"
            )
        if ACTION not in outputs:
            raise ValueError(f"LEMURS needs output feature {ACTION}, got {sorted(outputs)}{fix}")
        state, goal, action = inputs[OBS_STATE], inputs[OBS_GOAL], outputs[ACTION]
        n = state.shape[0] if len(state.shape) == 2 else -1
        expected = {
            OBS_STATE: (state, (n, STATE_DIM), FeatureType.STATE),
            OBS_GOAL: (goal, (n, GOAL_DIM), FeatureType.STATE),
            ACTION: (action, (n, ACTION_DIM), FeatureType.ACTION),
        }
        for key, (feature, shape, kind) in expected.items():
            if tuple(feature.shape) != shape or n < 1 or feature.type is not kind:
                got = f"{feature.type.value} {tuple(feature.shape)}"
                raise ValueError(
                    f"feature {key} must be {kind.value} of shape (n, {shape[1]}) with the same n for "
                    f"{OBS_STATE}, {OBS_GOAL} and {ACTION}; got {got}{fix}"
                )
        env = inputs.get(OBS_ENV)
        if env is not None:
            if len(env.shape) != 1:
                raise ValueError(f"feature {OBS_ENV} must be 1-D (E,), got {tuple(env.shape)}{fix}")
            geometry_feature_dim(env.shape[0])

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(self.max_horizon + 1))

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None
