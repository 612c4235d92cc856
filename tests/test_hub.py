"""cilm-push: dry-run folders that load again, cards that parse and say what they should, offline failures."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from huggingface_hub import DatasetCard, ModelCard
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from cilm_data.episode import Episode
from cilm_data.hub import CITATION_BIBTEX, dataset_card, format_number
from cilm_data.lerobot_io import DatasetInfo, read_dataset, split_episodes, write_dataset
from cilm_data.physics import Physics, step
from cilm_data.schema import ACTION, GEOMETRY_NAMES, OBS_ENV, OBS_GOAL, OBS_STATE
from tools.push import main as push_main

REPO_ROOT = Path(__file__).resolve().parent.parent
PHYSICS = Physics()
PASSAGE_GEOMETRY = np.array([0.3, 0.0, 0.6, 0.1], dtype=np.float32)


def goal_seeking_episode(
    rng: np.random.Generator, scenario: str, robots: int, frames: int, metadata: dict
) -> Episode:
    """A PD controller towards random goals, driven through the robot model."""
    start = rng.uniform(-2.0, -0.5, size=(robots, 2))
    goals = torch.tensor(rng.uniform(0.5, 2.0, size=(robots, 2)), dtype=torch.float32)
    states = torch.zeros(frames, robots, 4)
    states[0, :, :2] = torch.tensor(start, dtype=torch.float32)
    actions = torch.zeros(frames, robots, 2)
    for k in range(frames - 1):
        actions[k] = 2.0 * (goals - states[k, :, :2]) - 2.0 * states[k, :, 2:]
        states[k + 1] = step(states[k], actions[k], PHYSICS)
    actions[-1] = actions[-2]
    geometry = PASSAGE_GEOMETRY if scenario == "passage" else np.zeros(0, np.float32)
    return Episode(states.numpy(), goals.numpy(), actions.numpy(), scenario, geometry, metadata)


@pytest.fixture(scope="module")
def passage_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(0)
    episodes = [
        goal_seeking_episode(
            rng,
            "passage",
            3,
            30,
            {"source": "sim", "expert": "pd-controller", "seed": 100 + i, "success": i != 2},
        )
        for i in range(5)
    ]
    info = DatasetInfo("passage", 3, PHYSICS, split_episodes(5, (0.6, 0.2, 0.2)), {"kind": "sim", "seed": 7})
    root = write_dataset(episodes, tmp_path_factory.mktemp("data") / "passage_n3", info, progress=False)
    # A leftover of lerobot's image writer, which a push must leave out.
    (root / "images").mkdir()
    (root / "images" / "frame_000000.png").write_bytes(b"not uploaded")
    return root


@pytest.fixture(scope="module")
def video_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    rng = np.random.default_rng(1)
    metadata = [
        {
            "source": "video",
            "video": f"clip_{i}.mp4",
            "quality": {"idf1": float(rng.uniform(0.95, 1.0)), "swaps_suspected": int(i == 1)},
        }
        for i in range(3)
    ]
    episodes = [goal_seeking_episode(rng, "navigation", 2, 25, m) for m in metadata]
    info = DatasetInfo("navigation", 2, PHYSICS, split_episodes(3, (1 / 3, 1 / 3, 1 / 3)), {"kind": "video"})
    root = write_dataset(episodes, tmp_path_factory.mktemp("data") / "video_n2", info, progress=False)
    return root, metadata


@pytest.fixture(scope="module")
def training_run(tmp_path_factory: pytest.TempPathFactory, passage_dataset: Path) -> tuple[Path, dict]:
    """A run folder in lerobot's checkpoint layout, with a fresh LEMURS policy a few curriculum steps in."""
    from lerobot.common.train_utils import (
        get_step_checkpoint_dir,
        save_training_state,
        update_last_checkpoint,
    )

    from cilm_policy.configuration_lemurs import LEMURSConfig
    from cilm_policy.modeling_lemurs import LEMURSPolicy
    from cilm_policy.processor_lemurs import make_lemurs_pre_post_processors
    from cilm_policy.training import DatasetArgs, TrainConfig

    features = {
        OBS_STATE: PolicyFeature(FeatureType.STATE, (3, 4)),
        OBS_GOAL: PolicyFeature(FeatureType.STATE, (3, 2)),
        OBS_ENV: PolicyFeature(FeatureType.ENV, (len(PASSAGE_GEOMETRY),)),
    }
    config = LEMURSConfig(
        device="cpu",
        push_to_hub=False,
        k_max=9,
        c_n=2,
        obs_noise_sigma=0.02,
        input_features=features,
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (3, 2))},
    )
    torch.manual_seed(0)
    policy = LEMURSPolicy(config)
    for _ in range(4):
        policy.update()
    run = tmp_path_factory.mktemp("train") / "run"
    cfg = TrainConfig(
        dataset=DatasetArgs(repo_id="alice/passage-n3", root=str(passage_dataset)),
        policy=config,
        output_dir=run,
        steps=4,
    )
    checkpoint = get_step_checkpoint_dir(run, cfg.steps, 4)
    # What cilm-train writes per checkpoint (lerobot's save_checkpoint needs lerobot's own train config).
    pretrained = checkpoint / "pretrained_model"
    policy.save_pretrained(pretrained)
    cfg.save_pretrained(pretrained)
    for processor in make_lemurs_pre_post_processors(config):
        processor.save_pretrained(pretrained)
    save_training_state(checkpoint, 4, torch.optim.Adam(policy.parameters()))
    update_last_checkpoint(checkpoint)
    state = {name: value.clone() for name, value in policy.state_dict().items()}
    return run, {"state": state, "horizon": policy.current_horizon, "config": config}


def file_hashes(root: Path) -> dict[str, str]:
    return {
        path.relative_to(root).as_posix(): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(root.rglob("*"))
        if path.is_file()
    }


def error_lines(captured: str) -> list[str]:
    return [line for line in captured.splitlines() if line.startswith("cilm-push: error:")]


# --- datasets -------------------------------------------------------------------------------------


def test_dataset_dry_run_loads_again_and_its_card_says_what_it_holds(
    passage_dataset: Path, tmp_path: Path
) -> None:
    out = tmp_path / "upload"
    before = file_hashes(passage_dataset)
    assert (
        push_main(["dataset", str(passage_dataset), "--repo-id", "alice/passage-n3", "--dry-run", str(out)])
        == 0
    )
    assert file_hashes(passage_dataset) == before

    staged = file_hashes(out)
    expected = {name: digest for name, digest in before.items() if not name.startswith("images/")}
    assert {name: staged[name] for name in expected} == expected
    assert set(staged) - set(expected) == {"README.md", "assets/trajectories.png"}

    source = LeRobotDataset("alice/passage-n3", root=passage_dataset)
    copy = LeRobotDataset("alice/passage-n3", root=out)
    assert copy.num_episodes == source.num_episodes and copy.num_frames == source.num_frames
    for key in (OBS_STATE, OBS_GOAL, OBS_ENV, ACTION):
        torch.testing.assert_close(copy[17][key], source[17][key], rtol=0, atol=0)
    data = read_dataset(out, "alice/passage-n3")
    assert data.info.split == read_dataset(passage_dataset).info.split

    picture = cv2.imread(str(out / "assets" / "trajectories.png"))
    assert picture is not None and picture.shape[1] > 2 * picture.shape[0] and picture.std() > 10

    card = DatasetCard.load(out / "README.md")
    meta = card.data.to_dict()
    assert meta["license"] == "apache-2.0"
    assert {"LeRobot", "robotics", "passage"} <= set(meta["tags"])
    assert meta["task_categories"] == ["robotics"]
    assert meta["configs"] == [{"config_name": "default", "data_files": "data/*/*.parquet"}]
    body = card.text
    assert "**3 robots**" in body and "](assets/trajectories.png)" in body
    for name, value in PHYSICS.to_dict().items():
        assert f"| `{name}` | {format_number(value)} |" in body
    for split, members in data.info.split.items():
        assert f"| {split} | {len(members)} |" in body
    for name, value in zip(GEOMETRY_NAMES["passage"], PASSAGE_GEOMETRY, strict=True):
        assert f"| `{name}` | {format_number(float(value))} | {format_number(float(value))} |" in body
    assert "`pd-controller`" in body and "true in 4 of 5" in body and "5 distinct, 100 to 104" in body
    assert f"| `{OBS_STATE}` | float32 | `(3, 4)` |" in body
    assert 'LeRobotDataset("alice/passage-n3")' in body and 'root="path/to/passage-n3"' in body
    assert CITATION_BIBTEX in body


def test_dataset_card_reports_video_sources_and_their_tracking_quality(
    video_dataset: tuple[Path, list],
) -> None:
    root, metadata = video_dataset
    body = dataset_card(root, "alice/video-n2").text
    assert "**Kind:** video" in body and "**Geometry:** none" in body and "**2 robots**" in body
    assert all(f"`{m['video']}`" in body for m in metadata)
    idf1 = [m["quality"]["idf1"] for m in metadata]
    assert (
        f"| `quality.idf1` | mean {format_number(float(np.mean(idf1)))}, min {format_number(min(idf1))}"
        in body
    )
    assert OBS_ENV not in body.split("## Schema")[1].split("<details>")[0]


def test_dataset_dry_run_never_replaces_without_overwrite_nor_writes_into_the_dataset(
    passage_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "upload"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    args = ["dataset", str(passage_dataset), "--repo-id", "alice/passage-n3", "--dry-run", str(out)]
    assert push_main(args) == 2
    [message] = error_lines(capsys.readouterr().err)
    assert "already exists" in message and "--overwrite" in message
    assert (out / "keep.txt").read_text() == "mine"

    assert push_main([*args, "--overwrite"]) == 0
    assert not (out / "keep.txt").exists() and (out / "README.md").exists()

    before = file_hashes(passage_dataset)
    inside = [
        "dataset",
        str(passage_dataset),
        "--repo-id",
        "alice/a",
        "--dry-run",
        str(passage_dataset / "up"),
    ]
    assert push_main(inside) == 2
    [message] = error_lines(capsys.readouterr().err)
    assert "overlaps" in message
    assert file_hashes(passage_dataset) == before

    assert (
        push_main(
            ["dataset", str(passage_dataset), "--repo-id", "no-namespace", "--dry-run", str(tmp_path / "x")]
        )
        == 2
    )
    [message] = error_lines(capsys.readouterr().err)
    assert "USER/NAME" in message
    assert (
        push_main(
            ["dataset", str(tmp_path / "missing"), "--repo-id", "alice/a", "--dry-run", str(tmp_path / "y")]
        )
        == 2
    )
    assert len(error_lines(capsys.readouterr().err)) == 1


def _closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def run_push(args: list[str], env: dict[str, str], tmp_path: Path) -> subprocess.CompletedProcess:
    """``cilm-push`` in a fresh process, since huggingface_hub reads its settings at import."""
    base = {k: v for k, v in os.environ.items() if not k.startswith(("HF_", "TRANSFORMERS_", "HUGGING"))}
    base["HF_HOME"] = str(tmp_path / "hf_home")  # no stored token
    return subprocess.run(
        [sys.executable, "-m", "tools.push", *args],
        cwd=REPO_ROOT,
        env={**base, **env},
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"HF_HUB_OFFLINE": "1"}, ("HF_HUB_OFFLINE=1 is set", "--dry-run OUT")),
        ({"HF_ENDPOINT": "http://127.0.0.1:{port}"}, ("not logged in", "hf auth login")),
        (
            {"HF_ENDPOINT": "http://127.0.0.1:{port}", "HF_TOKEN": "hf_unused"},
            ("could not reach the Hub", "network"),
        ),
    ],
    ids=["offline", "not-logged-in", "no-network"],
)
def test_a_real_dataset_push_without_the_hub_fails_with_one_clear_error_and_changes_nothing(
    passage_dataset: Path, tmp_path: Path, env: dict[str, str], expected: tuple[str, str]
) -> None:
    env = {key: value.format(port=_closed_port()) for key, value in env.items()}
    before = file_hashes(passage_dataset)
    result = run_push(["dataset", str(passage_dataset), "--repo-id", "alice/passage-n3"], env, tmp_path)
    assert result.returncode == 2, result.stderr
    [message] = error_lines(result.stderr)
    assert all(text in message for text in expected), message
    assert file_hashes(passage_dataset) == before


# --- policies -------------------------------------------------------------------------------------


def test_policy_dry_run_loads_again_and_its_card_says_how_it_was_trained(
    training_run: tuple[Path, dict], tmp_path: Path
) -> None:
    from cilm_policy.modeling_lemurs import LEMURSPolicy

    run, trained = training_run
    out = tmp_path / "upload"
    before = file_hashes(run)
    assert push_main(["policy", str(run), "--repo-id", "alice/lemurs-passage", "--dry-run", str(out)]) == 0
    assert file_hashes(run) == before

    pretrained = (run / "checkpoints" / "last" / "pretrained_model").resolve()
    staged = file_hashes(out)
    assert {"config.json", "model.safetensors", "train_config.json", "README.md"} <= set(staged)
    assert any(name.startswith("policy_preprocessor") for name in staged)
    assert set(staged) == {*file_hashes(pretrained), "README.md"}
    assert not any(name.startswith("training_state") for name in staged)

    policy = LEMURSPolicy.from_pretrained(out, strict=True)
    loaded = policy.state_dict()
    assert loaded.keys() == trained["state"].keys()
    assert all(torch.equal(loaded[name], value) for name, value in trained["state"].items())
    assert policy.current_horizon == trained["horizon"]

    card = ModelCard.load(out / "README.md")
    meta = card.data.to_dict()
    assert meta["library_name"] == "lerobot" and meta["license"] == "apache-2.0"
    assert {"LeRobot", "robotics", "lemurs"} <= set(meta["tags"])
    assert meta["datasets"] == ["alice/passage-n3"]
    config = trained["config"]
    body = card.text
    assert f"K_e = min({config.k_max}, {config.k_start} + {config.c_k} floor(step / {config.c_n}))" in body
    assert f"K_e = {trained['horizon']} rollout steps, after 4 optimiser steps" in body
    assert f"sigma = {format_number(config.obs_noise_sigma)}" in body
    assert "trained on teams of 3" in body and "last of the run, step 4" in body
    assert "Not evaluated" in body
    assert 'LEMURSPolicy.from_pretrained("alice/lemurs-passage")' in body
    assert CITATION_BIBTEX in body


def test_policy_card_carries_the_cilm_eval_metrics(
    training_run: tuple[Path, dict], passage_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tools.evaluate import main as eval_main

    run, _ = training_run
    evaluation = tmp_path / "eval_test"
    eval_args = ["--policy.path", str(run), "--dataset.root", str(passage_dataset), "--episodes", "1"]
    assert eval_main([*eval_args, "--output_dir", str(evaluation)]) == 0
    out = tmp_path / "upload"
    args = ["policy", str(run), "--repo-id", "alice/lemurs-passage", "--dry-run", str(out)]
    assert push_main([*args, "--eval", str(evaluation), "--dataset-repo-id", "alice/other-data"]) == 0

    for name in ("metrics.json", "metrics.md", "trajectories.png"):
        assert (out / "eval" / "eval_test" / name).read_bytes() == (evaluation / name).read_bytes()
    card = ModelCard.load(out / "README.md")
    assert card.data.to_dict()["datasets"] == ["alice/other-data"]
    assert (evaluation / "metrics.md").read_text().strip() in card.text
    assert "](eval/eval_test/trajectories.png)" in card.text and "Not evaluated" not in card.text

    capsys.readouterr()
    assert push_main([*args, "--overwrite", "--eval", str(tmp_path)]) == 2
    [message] = error_lines(capsys.readouterr().err)
    assert "metrics.md" in message


def test_a_real_policy_push_offline_fails_with_one_clear_error_and_changes_nothing(
    training_run: tuple[Path, dict], tmp_path: Path
) -> None:
    run, _ = training_run
    before = file_hashes(run)
    result = run_push(
        ["policy", str(run), "--repo-id", "alice/lemurs-passage"], {"HF_HUB_OFFLINE": "1"}, tmp_path
    )
    assert result.returncode == 2, result.stderr
    [message] = error_lines(result.stderr)
    assert "HF_HUB_OFFLINE=1 is set" in message
    assert file_hashes(run) == before


def test_policy_push_refuses_what_would_not_load_again(
    training_run: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run, trained = training_run
    pretrained = tmp_path / "edited"
    shutil.copytree(run / "checkpoints" / "last" / "pretrained_model", pretrained)
    config = json.loads((pretrained / "config.json").read_text())
    wider = {**config, "attention_width": 2 * trained["config"].attention_width}
    (pretrained / "config.json").write_text(json.dumps(wider))
    args = ["--repo-id", "alice/lemurs-passage", "--dry-run", str(tmp_path / "upload")]
    assert push_main(["policy", str(pretrained), *args]) == 2
    [message] = error_lines(capsys.readouterr().err)
    assert "does not load" in message
    (pretrained / "config.json").write_text(json.dumps({**config, "type": "act"}))
    assert push_main(["policy", str(pretrained), *args]) == 2
    [message] = error_lines(capsys.readouterr().err)
    assert "'act' policy" in message
    assert push_main(["policy", str(tmp_path / "missing"), *args]) == 2
    assert len(error_lines(capsys.readouterr().err)) == 1
    assert not (tmp_path / "upload").exists()
