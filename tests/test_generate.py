"""Generation, the fast LeRobot write path, the dataset it produces, and ``cilm-generate``."""

from __future__ import annotations

import json
from pathlib import Path

import datasets
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from cilm_data.episode import Episode, EpisodeBatch
from cilm_data.experts import CallableExpert
from cilm_data.generate import EpisodeStream, GenerationConfig, GenerationError, generate
from cilm_data.lerobot_io import DatasetInfo, read_dataset, split_episodes, write_dataset
from cilm_data.physics import Physics
from cilm_data.sampling import WindowSampler
from cilm_data.scenarios import wall_penetration_m
from cilm_data.schema import (
    ACTION,
    OBS_ENV,
    OBS_GOAL,
    OBS_STATE,
    PAD_SUFFIX,
    SIDECAR_DATASET,
    SIDECAR_EPISODES,
)
from tools.generate import main

# A small arena so that short episodes succeed.
SMALL = Physics(arena_half_size_m=1.25)


def small_passage(seed: int = 0, episodes: int = 6) -> tuple[list[Episode], object]:
    return generate("passage", 3, episodes, steps=100, seed=seed, physics=SMALL, batch_size=4, progress=False)


@pytest.fixture(scope="module")
def passage_run() -> tuple[list[Episode], object]:
    return small_passage()


@pytest.fixture(scope="module")
def passage_root(passage_run, tmp_path_factory) -> Path:
    episodes, _ = passage_run
    info = DatasetInfo("passage", 3, SMALL, split_episodes(len(episodes)), {"kind": "sim", "expert": "orca"})
    return write_dataset(episodes, tmp_path_factory.mktemp("data") / "passage", info, progress=False)


def zero_controller(states: torch.Tensor, goals: torch.Tensor, geometry: torch.Tensor) -> torch.Tensor:
    return torch.zeros_like(states[..., 2:])


def test_generation_keeps_good_episodes_and_counts_the_rest(passage_run) -> None:
    episodes, summary = passage_run
    assert len(episodes) == summary.kept == summary.requested == 6
    assert summary.simulated == 4 * summary.batches >= 6
    assert summary.success_rate == pytest.approx((summary.simulated - summary.failed) / summary.simulated)
    for episode in episodes:
        assert episode.scenario == "passage" and episode.n_frames == 101 and episode.n_robots == 3
        positions = torch.from_numpy(episode.states[..., :2])
        distance = torch.cdist(positions, positions) + torch.eye(3) * 1e3
        assert distance.min() >= 2 * SMALL.robot_radius_m
        assert (
            wall_penetration_m(positions, torch.from_numpy(episode.geometry), SMALL.robot_radius_m).max() == 0
        )
        final = np.linalg.norm(episode.states[-1, :, :2] - episode.goals, axis=-1)
        assert final.max() <= 0.25
        meta = episode.metadata
        assert meta["source"] == "sim" and meta["expert"] == "orca" and meta["seed"] == 0 and meta["success"]
        assert meta["min_separation_m"] == pytest.approx(float(distance.min()), abs=1e-6)
    assert summary.min_separation_m == pytest.approx(min(ep.metadata["min_separation_m"] for ep in episodes))


def test_generation_is_deterministic_from_the_seed(passage_run) -> None:
    episodes, _ = passage_run
    again, _ = small_passage(seed=0)
    other, _ = small_passage(seed=1)
    for a, b in zip(episodes, again, strict=True):
        assert np.array_equal(a.states, b.states) and np.array_equal(a.actions, b.actions)
        assert np.array_equal(a.geometry, b.geometry) and a.metadata == b.metadata
    assert not np.array_equal(episodes[0].states, other[0].states)


@pytest.mark.slow
def test_worker_processes_give_the_same_episodes(passage_run) -> None:
    episodes, _ = passage_run
    parallel, _ = generate(
        "passage", 3, 6, steps=100, seed=0, physics=SMALL, batch_size=4, workers=2, progress=False
    )
    for a, b in zip(episodes, parallel, strict=True):
        assert np.array_equal(a.states, b.states) and a.metadata == b.metadata


def test_an_expert_that_cannot_succeed_fails_clearly_after_bounded_attempts() -> None:
    def crowd(states, goals, geometry):
        return -states[..., :2] * 10

    for controller, counted in ((zero_controller, "failed"), (crowd, "collided")):
        config = GenerationConfig(
            "navigation", 4, 3, steps=100, expert=CallableExpert(controller), batch_size=2
        )
        stream = EpisodeStream(config, progress=False)
        with pytest.raises(GenerationError, match="produced only 0 of 3 good navigation episodes"):
            list(stream)
        assert stream.summary.simulated == config.max_batches * 2 == 10
        assert getattr(stream.summary, counted) == 10 and stream.summary.kept == 0


def test_bad_generation_arguments_are_rejected() -> None:
    with pytest.raises(ValueError, match="steps must be an integer >= 2"):
        GenerationConfig("navigation", steps=1)
    with pytest.raises(ValueError, match="unknown expert"):
        GenerationConfig("navigation", expert="mppi")
    with pytest.raises(ValueError, match="registered name to use workers"):
        GenerationConfig("navigation", expert=CallableExpert(zero_controller), workers=2)
    assert GenerationConfig("passage").steps == 300 and GenerationConfig("navigation").steps == 200


@pytest.mark.parametrize("n", [1, 48])
def test_any_team_size_generates_and_round_trips(n: int, tmp_path: Path) -> None:
    # Robots that stand still reach goals within a tolerance wider than the arena.
    episodes, summary = generate(
        "navigation",
        n,
        2,
        steps=3,
        expert=CallableExpert(zero_controller),
        goal_tolerance_m=10.0,
        progress=False,
    )
    assert summary.kept == 2
    info = DatasetInfo("navigation", n, Physics(), split_episodes(2, (1.0, 0.0, 0.0)))
    back = read_dataset(write_dataset(episodes, tmp_path / "ds", info, progress=False))
    assert back.episodes[1].states.shape == (4, n, 4)
    assert np.array_equal(back.episodes[1].states, episodes[1].states)
    assert (back.episodes[0].metadata["min_separation_m"] is None) == (n == 1)


def test_dataset_round_trips_and_loads_in_lerobot_with_windows(passage_run, passage_root: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    episodes, _ = passage_run
    back = read_dataset(passage_root)
    assert back.info.scenario == "passage" and back.info.physics == SMALL
    for original, loaded in zip(episodes, back.episodes, strict=True):
        for name in ("states", "goals", "actions", "geometry"):
            assert np.array_equal(getattr(original, name), getattr(loaded, name))
        assert loaded.metadata == original.metadata

    fps = SMALL.fps
    deltas = {OBS_STATE: [k / fps for k in range(6)], ACTION: [k / fps for k in range(5)]}
    dataset = LeRobotDataset("local/cilm", root=passage_root, delta_timestamps=deltas)
    assert dataset.num_episodes == 6 and dataset.num_frames == 6 * 101
    last = dataset[100]  # frame 100, the last of episode 0
    assert last[OBS_STATE].shape == (6, 3, 4) and last[ACTION].shape == (5, 3, 2)
    assert last[OBS_STATE + PAD_SUFFIX].tolist() == [False] + [True] * 5
    first = dataset[101]  # episode 1 starts: nothing padded, nothing from episode 0
    assert not first[OBS_STATE + PAD_SUFFIX].any()
    assert torch.equal(first[OBS_STATE], torch.from_numpy(episodes[1].states[:6]))
    assert torch.equal(first[OBS_GOAL], torch.from_numpy(episodes[1].goals))
    assert torch.equal(first[OBS_ENV], torch.from_numpy(episodes[1].geometry))


def test_stats_are_physically_sane(passage_root: Path) -> None:
    stats = json.loads((passage_root / "meta" / "stats.json").read_text())
    half, limit = SMALL.arena_half_size_m, SMALL.accel_limit_mps2
    state = {k: np.asarray(v) for k, v in stats[OBS_STATE].items()}
    assert state["count"].item() == 6 * 101
    assert (np.abs(state["min"][:2]) <= half).all() and (np.abs(state["max"][:2]) <= half).all()
    assert (np.abs(state["mean"][:2]) < half).all() and (state["std"] > 0).all()
    assert (np.abs(state["max"][2:]) <= SMALL.max_speed_mps + 1e-6).all()
    action = {k: np.asarray(v) for k, v in stats[ACTION].items()}
    assert (np.abs(action["min"]) <= limit + 1e-6).all() and (np.abs(action["max"]) <= limit + 1e-6).all()
    geometry = np.asarray(stats[OBS_ENV]["mean"])
    assert geometry[1:] == pytest.approx([0.0, 0.6, 0.1])


def test_fast_write_equals_a_plain_lerobot_write(passage_run, tmp_path: Path) -> None:
    from lerobot.datasets import dataset_metadata, dataset_writer

    originals = (dataset_writer.embed_images, dataset_writer.datasets, dataset_metadata.write_info)
    episodes = passage_run[0][:3]
    info = DatasetInfo("passage", 3, SMALL, split_episodes(3))
    fast = write_dataset(episodes, tmp_path / "fast", info, fast=True, progress=False)
    plain = write_dataset(episodes, tmp_path / "plain", info, fast=False, progress=False)
    assert (dataset_writer.embed_images, dataset_writer.datasets, dataset_metadata.write_info) == originals
    assert dataset_writer.datasets is datasets

    def table(root: Path, pattern: str):
        (path,) = sorted(root.glob(pattern))
        return pq.read_table(path)

    for pattern in ("data/*/*.parquet", "meta/episodes/*/*.parquet", "meta/tasks.parquet", SIDECAR_EPISODES):
        assert table(fast, pattern).equals(table(plain, pattern)), pattern
    for name in ("meta/info.json", "meta/stats.json", SIDECAR_DATASET):
        assert json.loads((fast / name).read_text()) == json.loads((plain / name).read_text()), name


def test_windows_never_cross_an_episode_end(passage_root: Path) -> None:
    episodes = read_dataset(passage_root).episodes
    # Episodes of different lengths: cut them to 101, 61, 31, ... frames.
    cut = [
        Episode(**{**vars(ep), "states": ep.states[: 101 - 10 * k], "actions": ep.actions[: 101 - 10 * k]})
        for k, ep in enumerate(episodes)
    ]
    for batch_episodes in (episodes, cut):
        batch = EpisodeBatch.from_episodes(batch_episodes)
        sampler = WindowSampler(batch, torch.Generator().manual_seed(0), replacement=True)
        for horizon in (1, 5, 30, sampler.shortest_episode_frames - 1):
            window = sampler.sample(256, horizon)
            assert window.states.shape[1] == horizon + 1
            for row, start, index in zip(
                window.states, window.start.tolist(), window.episode_index.tolist(), strict=True
            ):
                frames = batch_episodes[index].states
                assert start >= 0 and start + horizon <= len(frames) - 1
                assert np.array_equal(row.numpy(), frames[start : start + horizon + 1])


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_cli_writes_a_dataset_and_prints_a_summary(tmp_path: Path, capsys) -> None:
    out = tmp_path / "nav"
    argv = ["--n-robots", "2", "--episodes", "4", "--batch-size", "4", "--workers", "1", "--seed", "3"]
    code, stdout, _ = run_cli([*argv, "--out", str(out), "--split", "0.5,0.25,0.25"], capsys)
    assert code == 0
    assert "kept 4 navigation episodes" in stdout and "success rate" in stdout and str(out) in stdout
    info = json.loads((out / SIDECAR_DATASET).read_text())
    assert (
        info["source"]["kind"] == "sim" and info["source"]["expert"] == "orca" and info["source"]["seed"] == 3
    )
    assert info["split"] == {"train": [0, 1], "val": [2], "test": [3]}
    assert read_dataset(out).episodes[0].n_frames == 201

    # Same arguments, same dataset; another seed, other data; --overwrite replaces.
    code, _, _ = run_cli([*argv, "--out", str(tmp_path / "again"), "--split", "0.5,0.25,0.25"], capsys)
    assert code == 0
    for pattern in ("data/*/*.parquet", "meta/episodes/*/*.parquet"):
        (a,), (b,) = sorted(out.glob(pattern)), sorted((tmp_path / "again").glob(pattern))
        assert pq.read_table(a).equals(pq.read_table(b))
    assert (out / "meta/stats.json").read_text() == (tmp_path / "again" / "meta/stats.json").read_text()
    other = [*argv[:-1], "4", "--out", str(out), "--overwrite"]
    assert run_cli(other, capsys)[0] == 0
    (a,), (b,) = sorted(out.glob("data/*/*.parquet")), sorted((tmp_path / "again").glob("data/*/*.parquet"))
    assert not pq.read_table(a).column(OBS_STATE).equals(pq.read_table(b).column(OBS_STATE))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again", "nav"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--scenario", "maze"], "unknown --scenario 'maze'"),
        (["--n-robots", "0"], "--n-robots must be >= 1"),
        (["--steps", "1"], "--steps must be >= 2"),
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--expert", "mppi"], "unknown expert 'mppi'"),
        (["--split", "0.8,0.2"], "three comma-separated fractions"),
        (["--n-robots", "six"], "invalid int value"),
    ],
)
def test_cli_rejects_bad_arguments_with_one_line(
    args: list[str], message: str, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "ds"
    code, stdout, stderr = run_cli([*args, "--out", str(out), "--workers", "1"], capsys)
    assert code == 2
    assert (
        message in stderr
        and len(stderr.strip().splitlines()) == 1
        and stderr.startswith("cilm-generate: error")
    )
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_cli_never_overwrites_without_permission_or_writes_where_it_cannot(tmp_path: Path, capsys) -> None:
    existing = tmp_path / "existing"
    existing.mkdir()
    (existing / "keep.txt").write_text("mine")
    code, _, stderr = run_cli(["--out", str(existing), "--workers", "1"], capsys)
    assert code == 2 and "already exists; pass --overwrite" in stderr
    assert (existing / "keep.txt").read_text() == "mine"

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    code, _, stderr = run_cli(["--out", str(blocker / "ds"), "--workers", "1"], capsys)
    assert code == 2 and "cannot write under" in stderr and len(stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file", "existing"]
