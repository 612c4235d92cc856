"""The one place that spells cilm's dataset keys, shapes, units and sidecar files.

Every other module imports these names; none writes the strings itself.

LeRobot features (per frame, ``n`` robots):

| key | dtype, shape | unit |
|---|---|---|
| ``observation.state`` | float32 ``(n, 4)`` | ``[px, py, vx, vy]``, metres and m/s, world frame |
| ``observation.goal`` | float32 ``(n, 2)`` | goal position, metres, world frame |
| ``observation.environment_state`` | float32 ``(E,)`` | scenario geometry (passage only), metres |
| ``action`` | float32 ``(n, 2)`` | acceleration command, m/s^2 |
| ``task`` | string | the scenario's instruction |
"""

from __future__ import annotations

from typing import Any

OBS_STATE = "observation.state"
OBS_GOAL = "observation.goal"
OBS_ENV = "observation.environment_state"
ACTION = "action"
TASK = "task"
PAD_SUFFIX = "_is_pad"

STATE_DIM = 4
GOAL_DIM = 2
ACTION_DIM = 2
STATE_NAMES = ["px_m", "py_m", "vx_mps", "vy_mps"]
GOAL_NAMES = ["gx_m", "gy_m"]
ACTION_NAMES = ["ax_mps2", "ay_mps2"]

SCENARIOS = ("navigation", "passage")
TASKS = {
    "navigation": "navigation: reach your goal without collisions",
    "passage": "passage: cross the wall through the gap and reach your goal without collisions",
}
# Scenario geometry as stored in ``observation.environment_state``; an empty tuple means none.
GEOMETRY_NAMES: dict[str, tuple[str, ...]] = {
    "navigation": (),
    "passage": ("gap_centre_x_m", "wall_y_m", "gap_width_m", "wall_thickness_m"),
}

DEFAULT_FPS = 20
# Sidecar files that lerobot ignores and ``push_to_hub`` uploads (paths relative to the root).
SIDECAR_DATASET = "meta/cilm.json"
SIDECAR_EPISODES = "meta/cilm_episodes.parquet"
SIDECAR_FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")


def geometry_dim(scenario: str) -> int:
    """Number of geometry features ``E`` of ``scenario``."""
    return len(GEOMETRY_NAMES[check_scenario(scenario)])


def check_scenario(scenario: str) -> str:
    """Return ``scenario`` if it is known, else raise a ``ValueError`` that lists the choices."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}: choose one of {', '.join(SCENARIOS)}")
    return scenario


def lerobot_features(scenario: str, n_robots: int) -> dict[str, dict[str, Any]]:
    """The LeRobot feature dictionary of a dataset of ``scenario`` with ``n_robots`` robots."""
    robots = [f"robot_{i}" for i in range(n_robots)]
    features: dict[str, dict[str, Any]] = {
        OBS_STATE: {"dtype": "float32", "shape": (n_robots, STATE_DIM), "names": [robots, STATE_NAMES]},
        OBS_GOAL: {"dtype": "float32", "shape": (n_robots, GOAL_DIM), "names": [robots, GOAL_NAMES]},
        ACTION: {"dtype": "float32", "shape": (n_robots, ACTION_DIM), "names": [robots, ACTION_NAMES]},
    }
    geometry = GEOMETRY_NAMES[check_scenario(scenario)]
    if geometry:
        features[OBS_ENV] = {"dtype": "float32", "shape": (len(geometry),), "names": list(geometry)}
    return features
