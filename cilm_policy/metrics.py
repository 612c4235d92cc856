"""The paper's evaluation metrics (Sec. IV-B, Table I) on batches of predicted and expert trajectories.

Nothing here knows which simulator or policy made the trajectories. Definitions, for ``L``
episodes of ``n`` robots and ``K+1`` frames (frame 0 included):

- ``L``: mean over frames, episodes and the ``4n`` state components of the squared error of
  positions and velocities;
- ``E_pos``: mean over frames, episodes and robots of ``||p - p_bar||_2`` (Eq. 7), metres;
- ``F``: discrete Fréchet distance between each robot's predicted and expert path, mean over
  robots and episodes, metres;
- ``n_comp``: robots within ``tolerance_m`` of their goal at the final frame, mean over episodes;
- ``collisions_per_episode``: collision onsets (below) per episode, mean over episodes;
- ``success_rate``: fraction of episodes in which every robot ends within ``tolerance_m`` of its
  goal.

``L`` is the paper's Eq. 2 summed over the ``K+1`` frames, divided by the ``K+1`` frames instead of
``K`` and by the ``4n`` state components: the scale of the paper's Table I, whose code averages
the squared error over every component.

A collision onset is a frame at which a pair of robots is in contact (centres closer than two
radii) and was not at the frame before; contact at frame 0 counts as an onset. A pair that
touches once and separates counts 1, however long the contact lasts.

Episodes may have different lengths: frames at and past ``lengths[l]`` are ignored, and ``L`` and
``E_pos`` weight every valid frame equally across episodes, as Eq. 7 does.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

METRIC_NAMES = ("L", "E_pos", "F", "n_comp", "collisions_per_episode", "success_rate")


@numba.njit(cache=True, nogil=True)
def _frechet_kernel(path_a: np.ndarray, path_b: np.ndarray) -> float:
    # Eiter & Mannila's coupling recursion, one row at a time: row[j] holds c(i, j) while row i is
    # written over row i - 1, and ``diag`` keeps c(i - 1, j - 1). Works on squared distances,
    # which the max/min recursion preserves, and takes one square root at the end.
    n_a, n_b, dim = path_a.shape[0], path_b.shape[0], path_a.shape[1]
    row = np.zeros(n_b)
    for i in range(n_a):
        diag = 0.0
        for j in range(n_b):
            squared = 0.0
            for c in range(dim):
                delta = path_a[i, c] - path_b[j, c]
                squared += delta * delta
            if i == 0:
                value = squared if j == 0 else max(row[j - 1], squared)
            elif j == 0:
                value = max(row[0], squared)
            else:
                value = max(min(row[j], row[j - 1], diag), squared)
            diag = row[j]
            row[j] = value
    return math.sqrt(row[n_b - 1])


@numba.njit(cache=True, nogil=True)
def _frechet_batch_kernel(
    paths_a: np.ndarray, paths_b: np.ndarray, lengths_a: np.ndarray, lengths_b: np.ndarray
) -> np.ndarray:
    out = np.empty(paths_a.shape[0])
    for p in range(paths_a.shape[0]):
        out[p] = _frechet_kernel(paths_a[p, : lengths_a[p]], paths_b[p, : lengths_b[p]])
    return out


def _as_float64(values: np.ndarray | torch.Tensor, name: str) -> np.ndarray:
    array = values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else np.asarray(values)
    array = np.ascontiguousarray(array, dtype=np.float64)
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or infinite values; metrics need finite trajectories")
    return array


def _check_path_pairs(paths_a: np.ndarray, paths_b: np.ndarray, batch_dims: int) -> None:
    ndim = batch_dims + 2
    if paths_a.ndim != ndim or paths_b.ndim != ndim:
        shape = "(K, D)" if batch_dims == 0 else "(P, K, D)"
        raise ValueError(
            f"paths must have shape {shape}, got {tuple(paths_a.shape)} and {tuple(paths_b.shape)}"
        )
    if paths_a.shape[:batch_dims] != paths_b.shape[:batch_dims] or paths_a.shape[-1] != paths_b.shape[-1]:
        raise ValueError(
            f"paths of shapes {tuple(paths_a.shape)} and {tuple(paths_b.shape)} do not pair up: they need "
            "the same number of paths and the same point dimension"
        )
    if paths_a.shape[-2] == 0 or paths_b.shape[-2] == 0:
        raise ValueError("a path needs at least one point")


def frechet_distance(path_a: np.ndarray | torch.Tensor, path_b: np.ndarray | torch.Tensor) -> float:
    """Discrete Fréchet distance (Eiter & Mannila 1994) between two polylines.

    O(K·M) time and O(M) memory, compiled with numba and releasing the GIL, so threads may call it
    concurrently. Equal to ``similaritymeasures.frechet_dist`` (the paper's implementation).

    Args:
        path_a: ``(K, D)`` points, e.g. a robot's positions over time, metres.
        path_b: ``(M, D)`` points; ``M`` may differ from ``K``.

    Returns:
        The distance, in the unit of the points.
    """
    a = _as_float64(path_a, "path_a")
    b = _as_float64(path_b, "path_b")
    _check_path_pairs(a, b, batch_dims=0)
    return float(_frechet_kernel(a, b))


def frechet_distances(paths_a: np.ndarray | torch.Tensor, paths_b: np.ndarray | torch.Tensor) -> np.ndarray:
    """Discrete Fréchet distance of each pair ``(paths_a[p], paths_b[p])``.

    Args:
        paths_a: ``(P, K, D)`` polylines.
        paths_b: ``(P, M, D)`` polylines.

    Returns:
        float64 ``(P,)`` distances.
    """
    a = _as_float64(paths_a, "paths_a")
    b = _as_float64(paths_b, "paths_b")
    _check_path_pairs(a, b, batch_dims=1)
    lengths_a = np.full(a.shape[0], a.shape[1], dtype=np.int64)
    lengths_b = np.full(b.shape[0], b.shape[1], dtype=np.int64)
    return _frechet_batch_kernel(a, b, lengths_a, lengths_b)


def _collision_onsets(positions: np.ndarray, frames: int, contact_distance_m: float) -> int:
    # positions (K+1, n, 2) of one episode; only the first ``frames`` frames count.
    n = positions.shape[1]
    if n < 2:
        return 0
    rows, cols = np.triu_indices(n, k=1)
    gaps = np.linalg.norm(positions[:frames, rows] - positions[:frames, cols], axis=-1)
    contact = gaps < contact_distance_m
    onset = contact.copy()
    onset[1:] &= ~contact[:-1]
    return int(onset.sum())


def _check_lengths(lengths: np.ndarray | torch.Tensor | None, n_episodes: int, n_frames: int) -> np.ndarray:
    if lengths is None:
        return np.full(n_episodes, n_frames, dtype=np.int64)
    frames = np.asarray(torch.as_tensor(lengths).cpu(), dtype=np.int64).reshape(-1)
    if frames.shape != (n_episodes,) or frames.min() < 1 or frames.max() > n_frames:
        raise ValueError(
            f"lengths must be {n_episodes} frame counts in [1, {n_frames}], got {frames.tolist()}"
        )
    return frames


def episode_outcomes(
    states: np.ndarray | torch.Tensor,
    goals: np.ndarray | torch.Tensor,
    tolerance_m: float = 0.25,
    robot_radius_m: float = 0.1,
    lengths: np.ndarray | torch.Tensor | None = None,
) -> dict[str, np.ndarray]:
    """What each episode's trajectories achieve on their own: goals reached and collisions.

    Args:
        states: ``(L, K+1, n, 4)`` states ``[px, py, vx, vy]``, metres and m/s.
        goals: ``(L, n, 2)`` goal positions, metres.
        tolerance_m: A robot has completed its task if it ends this close to its goal, metres.
        robot_radius_m: Robot radius; centres closer than twice it are in contact, metres.
        lengths: int ``(L,)`` number of valid frames of each episode (``<= K+1``); all by default.

    Returns:
        Arrays of shape ``(L,)``: ``n_comp``, ``collisions`` (onsets), ``success`` (bool),
        ``final_goal_distance_m`` (mean over robots) and ``frames`` (the valid frames).
    """
    trajectories = _as_float64(states, "states")
    goal = _as_float64(goals, "goals")
    if trajectories.ndim != 4 or trajectories.shape[-1] != 4 or trajectories.shape[0] == 0:
        raise ValueError(
            f"states must have shape (L, K+1, n, 4) with L >= 1, got {tuple(trajectories.shape)}"
        )
    n_episodes, n_frames, n_robots, _ = trajectories.shape
    if goal.shape != (n_episodes, n_robots, 2):
        raise ValueError(f"goals must have shape {(n_episodes, n_robots, 2)}, got {tuple(goal.shape)}")
    if not tolerance_m > 0 or not robot_radius_m > 0:
        raise ValueError(
            f"tolerance_m and robot_radius_m must be > 0, got {tolerance_m} and {robot_radius_m}"
        )
    frames = _check_lengths(lengths, n_episodes, n_frames)
    final = trajectories[np.arange(n_episodes), frames - 1, :, :2]
    goal_distance = np.linalg.norm(final - goal, axis=-1)
    reached = goal_distance <= tolerance_m
    contact_m = 2.0 * robot_radius_m
    collisions = [
        _collision_onsets(trajectories[ep, :, :, :2], frames[ep], contact_m) for ep in range(n_episodes)
    ]
    return {
        "n_comp": reached.sum(axis=1),
        "collisions": np.array(collisions, dtype=np.int64),
        "success": reached.all(axis=1),
        "final_goal_distance_m": goal_distance.mean(axis=1),
        "frames": frames,
    }


def episode_metrics(
    predicted: np.ndarray | torch.Tensor,
    expert: np.ndarray | torch.Tensor,
    goals: np.ndarray | torch.Tensor,
    tolerance_m: float = 0.25,
    robot_radius_m: float = 0.1,
    lengths: np.ndarray | torch.Tensor | None = None,
) -> dict[str, np.ndarray]:
    """The metrics of each episode (see the module docstring for the definitions).

    Args:
        predicted: ``(L, K+1, n, 4)`` rolled-out states ``[px, py, vx, vy]``, metres and m/s.
        expert: ``(L, K+1, n, 4)`` demonstrated states.
        goals: ``(L, n, 2)`` goal positions, metres.
        tolerance_m: A robot has completed its task if it ends this close to its goal, metres.
        robot_radius_m: Robot radius; centres closer than twice it are in contact, metres.
        lengths: int ``(L,)`` number of valid frames of each episode (``<= K+1``); all by default.

    Returns:
        Arrays of shape ``(L,)``: ``L``, ``E_pos``, ``F`` (mean over robots), and the
        :func:`episode_outcomes` of ``predicted``. ``frames`` weights ``L`` and ``E_pos`` across
        episodes in :func:`summarise`.
    """
    outcomes = episode_outcomes(predicted, goals, tolerance_m, robot_radius_m, lengths)
    pred = _as_float64(predicted, "predicted")
    demo = _as_float64(expert, "expert")
    if pred.shape != demo.shape:
        raise ValueError(
            f"predicted and expert must have the same shape (L, K+1, n, 4), got {tuple(pred.shape)} and "
            f"{tuple(demo.shape)}"
        )
    n_episodes, n_frames, n_robots, _ = pred.shape
    frames = outcomes["frames"]
    valid = np.arange(n_frames)[None, :] < frames[:, None]

    error = pred - demo
    squared = (error**2).sum(axis=(2, 3))
    loss = (squared * valid).sum(axis=1) / (frames * 4 * n_robots)
    position_error = np.linalg.norm(error[..., :2], axis=-1).mean(axis=-1)
    e_pos = (position_error * valid).sum(axis=1) / frames

    paths_pred = np.ascontiguousarray(pred[..., :2].transpose(0, 2, 1, 3).reshape(-1, n_frames, 2))
    paths_demo = np.ascontiguousarray(demo[..., :2].transpose(0, 2, 1, 3).reshape(-1, n_frames, 2))
    path_lengths = np.repeat(frames, n_robots)
    frechet = _frechet_batch_kernel(paths_pred, paths_demo, path_lengths, path_lengths)
    return {"L": loss, "E_pos": e_pos, "F": frechet.reshape(n_episodes, n_robots).mean(axis=1), **outcomes}


def summarise_outcomes(outcomes: dict[str, np.ndarray]) -> dict[str, float]:
    """Reduce :func:`episode_outcomes` output to ``n_comp``, ``collisions_per_episode`` and
    ``success_rate``, means over episodes."""
    return {
        "n_comp": float(outcomes["n_comp"].mean()),
        "collisions_per_episode": float(outcomes["collisions"].mean()),
        "success_rate": float(outcomes["success"].mean()),
    }


def summarise(per_episode: dict[str, np.ndarray]) -> dict[str, float]:
    """Reduce :func:`episode_metrics` output to the six figures of ``METRIC_NAMES``.

    ``L`` and ``E_pos`` weight episodes by their valid frames (one mean over all frames); the others
    are plain means over episodes.
    """
    weights = per_episode["frames"] / per_episode["frames"].sum()
    return {
        "L": float((per_episode["L"] * weights).sum()),
        "E_pos": float((per_episode["E_pos"] * weights).sum()),
        "F": float(per_episode["F"].mean()),
        **summarise_outcomes(per_episode),
    }


def trajectory_metrics(
    predicted: np.ndarray | torch.Tensor,
    expert: np.ndarray | torch.Tensor,
    goals: np.ndarray | torch.Tensor,
    tolerance_m: float = 0.25,
    robot_radius_m: float = 0.1,
    lengths: np.ndarray | torch.Tensor | None = None,
) -> dict[str, float]:
    """The paper's metrics over a set of episodes: ``METRIC_NAMES`` mapped to floats.

    Same arguments as :func:`episode_metrics`; see the module docstring for the definitions.
    """
    return summarise(episode_metrics(predicted, expert, goals, tolerance_m, robot_radius_m, lengths))
