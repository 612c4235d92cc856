"""LeRobot pre- and post-processing pipelines of the LEMURS policy.

Pre: rename (none) -> LeRobot's batch step (1-D environment state) -> :class:`AddTeamBatchDimensionStep`
(one team's ``(n, 4)`` states and ``(n, 2)`` goals) -> device -> identity normalisation.
Post: identity unnormalisation -> CPU. The normalisation steps stay in the pipeline, configured as
the identity, so that the saved processors have LeRobot's usual layout.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from cilm_data.schema import OBS_GOAL, OBS_STATE
from cilm_policy.configuration_lemurs import LEMURSConfig


@dataclass
@ProcessorStepRegistry.register(name="cilm_lemurs_add_team_batch_dimension")
class AddTeamBatchDimensionStep(ObservationProcessorStep):
    """Add a batch axis to a single team's observation: states ``(n, 4)`` and goals ``(n, 2)``.

    LeRobot's own batch step only batches 1-D states, but a team's state is 2-D.
    """

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        for key in (OBS_STATE, OBS_GOAL):
            value = observation.get(key)
            if isinstance(value, torch.Tensor) and value.dim() == 2:
                observation[key] = value[None]
        return observation

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def make_lemurs_pre_post_processors(
    config: LEMURSConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build the LEMURS processors (see the module docstring).

    Args:
        config: The policy config (its ``normalization_mapping`` is the identity).
        dataset_stats: Dataset statistics, kept in the normalisation steps but not applied.
    """
    steps = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[
            steps.rename_observations,
            steps.add_batch_dim,
            AddTeamBatchDimensionStep(),
            steps.to_device,
            steps.normalize,
        ],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
