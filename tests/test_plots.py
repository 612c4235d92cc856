"""The figures are real PNG files with drawn content, and bad input is refused with a clear error."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from cilm_policy.plots import plot_sigma_comparison, plot_training_curves, plot_trajectories

WALL_GREY = round(0.35 * 255)


def read_png(path: Path) -> np.ndarray:
    assert path.is_file() and path.stat().st_size > 0
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None, f"{path} does not decode as an image"
    return image


def assert_drawn(image: np.ndarray) -> None:
    # Far from a blank canvas: many distinct colours and a good share of non-white pixels.
    colours = np.unique(image.reshape(-1, 3), axis=0)
    assert len(colours) > 50
    assert (image.min(axis=-1) < 200).mean() > 0.01


def wall_pixels(image: np.ndarray) -> int:
    return int((np.abs(image.astype(int) - WALL_GREY) <= 2).all(axis=-1).sum())


def straight_episode(robots: int, frames: int, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    start = np.stack([np.linspace(-2, 2, robots), np.full(robots, -2.0)], axis=-1)
    goals = start * np.array([1.0, -1.0])
    fraction = np.linspace(0, 1, frames)[:, None, None]
    return start + fraction * (goals - start) + offset, goals


def test_trajectories_navigation_and_passage(tmp_path: Path) -> None:
    expert, goals = straight_episode(robots=6, frames=40)
    predicted, _ = straight_episode(robots=6, frames=40, offset=0.2)
    navigation = plot_trajectories(
        torch.from_numpy(expert), predicted, goals, np.zeros(0), "navigation", tmp_path / "nav.png"
    )
    passage = plot_trajectories(
        expert, predicted, goals, np.array([0.5, 0.0, 0.5, 0.1]), "passage", tmp_path / "sub" / "passage.png"
    )
    nav_image, passage_image = read_png(navigation), read_png(passage)
    assert_drawn(nav_image)
    assert_drawn(passage_image)
    # Anti-aliased text and lines hit the wall grey too, but only in a few pixels.
    assert wall_pixels(passage_image) > 20 * max(1, wall_pixels(nav_image))


def test_trajectories_of_several_episodes(tmp_path: Path) -> None:
    episodes = [straight_episode(robots=3, frames=frames) for frames in (20, 35, 50)]
    one = read_png(
        plot_trajectories(
            episodes[0][0], episodes[0][0], episodes[0][1], [], "navigation", tmp_path / "a.png"
        )
    )
    states = [np.concatenate([e, np.zeros_like(e)], axis=-1) for e, _ in episodes]
    many = read_png(
        plot_trajectories(
            states, states, [g for _, g in episodes], np.zeros((3, 0)), "navigation", tmp_path / "b.png"
        )
    )
    assert many.shape[1] > 2 * one.shape[1]
    assert_drawn(many)


def test_trajectories_reject_bad_input(tmp_path: Path) -> None:
    expert, goals = straight_episode(robots=3, frames=10)
    with pytest.raises(ValueError, match="ending in .png"):
        plot_trajectories(expert, expert, goals, [], "navigation", tmp_path / "plot.jpg")
    with pytest.raises(ValueError, match="same episodes"):
        plot_trajectories(
            [expert, expert], [expert], [goals, goals], np.zeros((2, 0)), "navigation", tmp_path / "x.png"
        )
    with pytest.raises(ValueError, match="passage geometry has 4 values"):
        plot_trajectories(expert, expert, goals, np.zeros(0), "passage", tmp_path / "x.png")
    with pytest.raises(ValueError, match="unknown scenario"):
        plot_trajectories(expert, expert, goals, np.zeros(0), "maze", tmp_path / "x.png")
    assert not list(tmp_path.iterdir())


def training_runs() -> dict[str, list[dict]]:
    runs = {}
    for label, start, horizon in (("curriculum", 0.5, True), ("fixed K=5", 0.8, False)):
        records = []
        for step in range(0, 1000, 50):
            # Training rows and validation rows interleave in the log, as cilm-train writes them.
            records.append({"step": step, "loss": start, "horizon": 5 + step // 150 if horizon else 5})
            records.append(
                {"step": step, "val_L": start / (1 + step / 100), "val_F": 2 * start / (1 + step / 300)}
            )
        runs[label] = records
    return runs


def test_training_curves(tmp_path: Path) -> None:
    image = read_png(plot_training_curves(training_runs(), tmp_path / "curves.png", title="navigation n=6"))
    assert_drawn(image)
    without_horizon = {
        label: [{k: v for k, v in r.items() if k != "horizon"} for r in run]
        for label, run in training_runs().items()
    }
    narrower = read_png(plot_training_curves(without_horizon, tmp_path / "curves2.png"))
    assert narrower.shape[1] < image.shape[1]


def test_training_curves_reject_bad_input(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no training records"):
        plot_training_curves({}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="no training records"):
        plot_training_curves({"curriculum": []}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="record 1 of run 'a' has no 'step'"):
        plot_training_curves({"a": [{"step": 0, "val_L": 1.0}, {"val_L": 1.0}]}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="finite value of 'val_F'"):
        plot_training_curves({"a": [{"step": 0, "val_L": 1.0, "val_F": float("nan")}]}, tmp_path / "x.png")
    assert not list(tmp_path.iterdir())


def test_sigma_comparison(tmp_path: Path) -> None:
    results = {
        sigma: {"L": 0.05 - sigma / 10, "E_pos": 0.3, "F": 0.35 - sigma / 5, "n_comp": 10 + 4 * sigma}
        for sigma in (0.0, 0.1, 0.25)
    }
    image = read_png(plot_sigma_comparison(results, tmp_path / "sigma.png"))
    assert_drawn(image)
    with pytest.raises(ValueError, match="no results"):
        plot_sigma_comparison({}, tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"sigma=0.1 has no finite \['n_comp'\]"):
        plot_sigma_comparison(
            {0.0: results[0.0], 0.1: {"L": 1.0, "E_pos": 1.0, "F": 1.0}}, tmp_path / "x.png"
        )
