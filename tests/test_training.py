"""cilm-train: lerobot's checkpoint layout, exact resume, validation curves, and refusals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from synthetic import write_navigation_dataset

from cilm_policy.modeling_lemurs import LEMURSPolicy
from cilm_policy.training import read_train_log
from tools.train import main as train_main

SMALL_RUN = [
    "--policy.type=lemurs",
    "--policy.device=cpu",
    "--policy.k_max=8",
    "--policy.c_n=2",
    "--batch_size=8",
    "--log_freq=2",
    "--save_freq=6",
    "--eval_freq=6",
    "--val_episodes=2",
    "--seed=3",
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("data") / "nav"
    return write_navigation_dataset(root, n_episodes=20, n_robots=4, n_frames=40)


def _train(dataset: Path, out: Path, *extra: str) -> int:
    return train_main([f"--dataset.root={dataset}", f"--output_dir={out}", *SMALL_RUN, *extra])


def test_checkpoints_have_lerobots_layout_and_load(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert _train(dataset, out, "--steps=12") == 0
    checkpoints = out / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir()) == ["000006", "000012", "best", "last"]
    last = checkpoints / "last"
    assert last.is_symlink() and last.resolve().name == "000012"
    for name in ("config.json", "model.safetensors", "train_config.json"):
        assert (last / "pretrained_model" / name).exists()
    step = json.loads((last / "training_state" / "training_step.json").read_text())["step"]
    assert step == 12
    policy = LEMURSPolicy.from_pretrained(last / "pretrained_model", strict=True)
    assert policy.current_horizon == min(8, 5 + 12 // 2)
    validation = [r for r in read_train_log(out) if "val_L" in r]
    assert [r["step"] for r in validation] == [6, 12]
    assert all(r["val_L"] > 0 and r["val_F"] > 0 for r in validation)
    best = json.loads((checkpoints / "best" / "val.json").read_text())
    assert best["val_L"] == min(r["val_L"] for r in validation)


def test_resume_continues_exactly(dataset: Path, tmp_path: Path) -> None:
    straight, split = tmp_path / "straight", tmp_path / "split"
    assert _train(dataset, straight, "--steps=12") == 0
    assert _train(dataset, split, "--steps=6") == 0
    assert train_main([f"--output_dir={split}", "--resume=true", "--steps=12"]) == 0

    def weights(run: Path) -> dict[str, torch.Tensor]:
        return load_file(run / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")

    def optimizer_state(run: Path) -> dict[str, torch.Tensor]:
        return load_file(run / "checkpoints" / "last" / "training_state" / "optimizer_state.safetensors")

    pairs = ((weights(straight), weights(split)), (optimizer_state(straight), optimizer_state(split)))
    for left, right in pairs:
        assert left.keys() == right.keys()
        for key in left:
            torch.testing.assert_close(left[key], right[key], rtol=0, atol=0, msg=key)
    losses = {run: [r["loss"] for r in read_train_log(run) if "loss" in r] for run in (straight, split)}
    assert losses[straight] == losses[split]


def test_existing_output_is_refused_without_resume_or_overwrite(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    assert _train(dataset, out, "--steps=2") == 2
    assert "--resume=true" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert _train(dataset, out, "--steps=2", "--overwrite=true") == 0
    assert not (out / "keep.txt").exists()


def test_non_finite_loss_stops_and_keeps_the_last_checkpoint(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    code = _train(dataset, out, "--steps=12", "--save_freq=1", "--policy.optimizer_lr=1e30")
    assert code == 1
    message = capsys.readouterr().err
    assert "loss became" in message and "last good checkpoint" in message
    last = out / "checkpoints" / "last"
    LEMURSPolicy.from_pretrained(last / "pretrained_model", strict=True)
    stopped_at = json.loads((last / "training_state" / "training_step.json").read_text())["step"]
    assert 1 <= stopped_at < 12


@pytest.mark.parametrize(
    ("flags", "needle"),
    [
        (["--steps=0"], "--steps must be >= 1"),
        (["--policy.k_max=60"], "set policy.k_max"),
        (["--dataset.val_split=nope"], "unknown split"),
    ],
)
def test_bad_flags_get_one_clear_error(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], flags: list[str], needle: str
) -> None:
    assert _train(dataset, tmp_path / "run", *flags) == 2
    assert needle in capsys.readouterr().err
