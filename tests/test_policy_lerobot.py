"""LEMURS as a LeRobot policy: config, dataset metadata, save/load, processors, real LeRobot batches."""

from __future__ import annotations

import json

import pytest
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.optim import AdamConfig
from synthetic import random_team, team_features, write_navigation_dataset

from cilm_data.physics import Physics
from cilm_data.schema import ACTION, OBS_GOAL, OBS_STATE, PAD_SUFFIX
from cilm_policy import LEMURSConfig, LEMURSPolicy, make_lemurs_pre_post_processors

N_ROBOTS = 4
PHYSICS = Physics(accel_limit_mps2=1.5, max_speed_mps=0.8)


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("lemurs") / "navigation"
    return write_navigation_dataset(root, n_episodes=6, n_robots=N_ROBOTS, n_frames=30, physics=PHYSICS)


def make_config(**overrides) -> LEMURSConfig:
    return LEMURSConfig(device="cpu", **team_features(N_ROBOTS), **overrides)


def test_the_policy_is_registered_with_lerobot():
    assert PreTrainedConfig.get_choice_class("lemurs") is LEMURSConfig
    assert LEMURSPolicy.name == "lemurs" and LEMURSPolicy.config_class is LEMURSConfig


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"comm_radius_m": 0.0}, "comm_radius_m must be > 0"),
        ({"k_nearest": 0}, "k_nearest must be >= 1"),
        ({"obs_noise_sigma": -0.1}, "obs_noise_sigma must be >= 0"),
        ({"energy_gradient": "slow"}, "energy_gradient must be one of fast, exact"),
        ({"curriculum": "random"}, "curriculum must be one of baby_steps, fixed, adaptive"),
        ({"k_start": 10, "k_max": 5}, "k_start \\(10\\) must be <= k_max \\(5\\)"),
        ({"curriculum": "fixed", "fixed_horizon": 0}, "k must be >= 1"),
        ({"physics": {"dt": 0.1}}, "unknown physics keys"),
        ({"attention_depth": 0}, "attention_width and attention_depth must be >= 1"),
    ],
)
def test_bad_settings_are_rejected_with_a_clear_message(overrides, message):
    with pytest.raises(ValueError, match=message):
        make_config(**overrides)


def test_normalisation_must_stay_the_identity():
    from lerobot.configs import NormalizationMode

    mapping = {"STATE": NormalizationMode.MEAN_STD, "ENV": NormalizationMode.IDENTITY}
    with pytest.raises(ValueError, match="must be IDENTITY"):
        make_config(normalization_mapping={**mapping, "ACTION": NormalizationMode.IDENTITY})


def test_presets_and_windows():
    config = make_config(optimizer_lr=0.004, optimizer_grad_clip_norm=5.0, k_max=12)
    optimizer = config.get_optimizer_preset()
    assert isinstance(optimizer, AdamConfig)
    assert (optimizer.lr, optimizer.weight_decay, optimizer.grad_clip_norm) == (0.004, 0.0, 5.0)
    assert config.get_scheduler_preset() is None
    assert config.observation_delta_indices == list(range(13))
    assert config.action_delta_indices is None and config.reward_delta_indices is None
    assert make_config(curriculum="fixed", fixed_horizon=5).observation_delta_indices == list(range(6))


def test_features_must_describe_a_team():
    features = team_features(N_ROBOTS)
    features["input_features"][OBS_STATE] = PolicyFeature(FeatureType.STATE, (N_ROBOTS * 4,))
    with pytest.raises(ValueError, match="observation.state must be STATE of shape \\(n, 4\\)"):
        LEMURSConfig(device="cpu", **features).validate_features()
    features = team_features(N_ROBOTS)
    features["output_features"][ACTION] = PolicyFeature(FeatureType.ACTION, (N_ROBOTS + 1, 2))
    with pytest.raises(ValueError, match="action must be ACTION"):
        LEMURSPolicy(LEMURSConfig(device="cpu", **features))
    with pytest.raises(ValueError, match="needs input features"):
        LEMURSPolicy(LEMURSConfig(device="cpu"))


def test_the_robot_model_comes_from_the_dataset(dataset_root):
    meta = LeRobotDatasetMetadata("local/synthetic", root=dataset_root)
    policy = LEMURSPolicy(make_config(k_max=20), dataset_meta=meta)
    assert Physics.from_dict(policy.config.physics) == PHYSICS
    assert policy.physics == PHYSICS
    with pytest.raises(ValueError, match="differs from the dataset's robot model .* in accel_limit_mps2"):
        LEMURSPolicy(make_config(k_max=20, physics=Physics().to_dict()), dataset_meta=meta)
    with pytest.raises(ValueError, match="shortest episode .* has K=29; set policy.k_max"):
        LEMURSPolicy(make_config(k_max=30), dataset_meta=meta)
    # Without a dataset the default robot model is recorded in the config, so checkpoints carry it.
    assert Physics.from_dict(LEMURSPolicy(make_config()).config.physics) == Physics()


@pytest.mark.parametrize("curriculum", ["baby_steps", "adaptive"])
def test_save_and_load_round_trip_weights_and_curriculum(tmp_path, curriculum):
    torch.manual_seed(0)
    policy = LEMURSPolicy(
        make_config(curriculum=curriculum, k_start=2, c_n=3, k_max=9, physics=PHYSICS.to_dict())
    )
    for _ in range(7):
        policy.update()
    for loss in (1.0, 1.0, 1.0, 0.99):
        policy.observe_validation_loss(loss)
    horizon = policy.current_horizon
    assert horizon == (2 + 7 // 3 if curriculum == "baby_steps" else 3)
    policy.save_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["type"] == "lemurs"
    loaded = LEMURSPolicy.from_pretrained(tmp_path, strict=True)
    assert loaded.current_horizon == horizon
    assert int(loaded.curriculum_step) == 7
    assert loaded.physics == PHYSICS
    original, restored = policy.state_dict(), loaded.state_dict()
    assert original.keys() == restored.keys()
    for key, value in original.items():
        assert torch.equal(value, restored[key]), key
    generator = torch.Generator().manual_seed(1)
    states, goals = random_team(generator, 3, N_ROBOTS)
    torch.testing.assert_close(loaded.actions(states, goals), policy.actions(states, goals), rtol=0, atol=0)


@pytest.mark.parametrize("mode", ["fast", "exact"])
def test_select_action_through_the_processors_handles_one_team_and_batches(mode):
    policy = LEMURSPolicy(make_config(energy_gradient=mode))
    preprocessor, postprocessor = make_lemurs_pre_post_processors(policy.config)
    generator = torch.Generator().manual_seed(2)
    states, goals = random_team(generator, 5, N_ROBOTS)
    one = preprocessor({OBS_STATE: states[0], OBS_GOAL: goals[0]})
    assert one[OBS_STATE].shape == (1, N_ROBOTS, 4) and one[OBS_GOAL].shape == (1, N_ROBOTS, 2)
    action = postprocessor(policy.select_action(one))
    expected = policy.actions(states, goals)
    torch.testing.assert_close(action[0], expected[0])
    torch.testing.assert_close(policy.select_action({OBS_STATE: states[0], OBS_GOAL: goals[0]}), expected[0])
    batched = policy.select_action(preprocessor({OBS_STATE: states, OBS_GOAL: goals}))
    torch.testing.assert_close(batched, expected)
    chunk = policy.predict_action_chunk({OBS_STATE: states, OBS_GOAL: goals})
    assert chunk.shape == (5, 1, N_ROBOTS, 2)
    torch.testing.assert_close(chunk[:, 0], expected)


def test_forward_on_lerobot_windows_masks_padding_and_slices_to_the_horizon(dataset_root):
    meta = LeRobotDatasetMetadata("local/synthetic", root=dataset_root)
    policy = LEMURSPolicy(make_config(k_start=3, k_max=12), dataset_meta=meta)
    dataset = LeRobotDataset(
        "local/synthetic", root=dataset_root, delta_timestamps=resolve_delta_timestamps(policy.config, meta)
    )
    preprocessor, _ = make_lemurs_pre_post_processors(policy.config)
    last_frames = [len(dataset) - 1 - k for k in range(8)]
    batch = torch.utils.data.default_collate([dataset[i] for i in [0, 1, *last_frames]])
    batch = preprocessor(batch)
    assert batch[OBS_STATE].shape == (10, 13, N_ROBOTS, 4)
    assert batch[OBS_STATE + PAD_SUFFIX][2:].any()
    loss, metrics = policy.forward(batch)
    assert torch.isfinite(loss) and loss > 0
    assert metrics["horizon"] == 3
    loss.backward()
    assert all(p.grad is not None for p in policy.parameters())
    # The same windows through loss_on_window, cut to the horizon by hand.
    states = batch[OBS_STATE][:, :4]
    expected, _ = policy.loss_on_window(
        states, batch[OBS_GOAL][:, 0], None, 3, pad=batch[OBS_STATE + PAD_SUFFIX][:, :4]
    )
    torch.testing.assert_close(loss, expected)
    with pytest.raises(ValueError, match="needs windows of 4 frames"):
        policy.forward({OBS_STATE: states[:, :3], OBS_GOAL: batch[OBS_GOAL]})
