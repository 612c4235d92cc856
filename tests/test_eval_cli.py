"""cilm-eval: the six figures for a checkpoint, said which checkpoint and sigma, and refusals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from synthetic import write_navigation_dataset

from cilm_data.physics import Physics
from tools.evaluate import main as eval_main
from tools.train import main as train_main

SIX = {"L", "E_pos", "F", "n_comp", "collisions_per_episode", "success_rate"}


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("eval")
    data = write_navigation_dataset(folder / "data", n_episodes=20, n_robots=4, n_frames=40)
    run = folder / "run"
    flags = ["--policy.type=lemurs", "--policy.device=cpu", "--policy.k_max=8", "--steps=3", "--batch_size=4"]
    assert train_main([f"--dataset.root={data}", f"--output_dir={run}", "--eval_freq=0", *flags]) == 0
    return data, run


@pytest.mark.parametrize("sim", ["dynamics", "vmas"])
def test_eval_reports_six_figures_and_the_checkpoint(
    trained: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], sim: str
) -> None:
    data, run = trained
    out = tmp_path / "eval"
    args = [f"--policy.path={run}", f"--dataset.root={data}", "--episodes=2", f"--sim={sim}", "--sigma=0.1"]
    assert eval_main([*args, f"--output_dir={out}"]) == 0
    printed = capsys.readouterr().out
    assert "last checkpoint at step 3" in printed and sim in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["metrics"]) >= SIX and metrics["sigma"] == 0.1 and metrics["sim"] == sim
    assert metrics["checkpoint"]["which"] == "last" and metrics["checkpoint"]["step"] == 3
    assert (out / "metrics.md").exists() and (out / "trajectories.png").stat().st_size > 1000


def test_a_policy_runs_on_another_team_size(trained: tuple[Path, Path], tmp_path: Path) -> None:
    _, run = trained
    other = write_navigation_dataset(tmp_path / "six", n_episodes=10, n_robots=6, n_frames=30)
    assert eval_main([f"--policy.path={run}", f"--dataset.root={other}", "--episodes=1"]) == 0


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--sigma=-0.1"], "--sigma must be >= 0"),
        (["--split=nope"], "unknown split"),
        (["--checkpoint=best"], "no best checkpoint"),
    ],
)
def test_bad_input_gets_one_clear_error(
    trained: tuple[Path, Path], capsys: pytest.CaptureFixture[str], extra: list[str], needle: str
) -> None:
    data, run = trained
    assert eval_main([f"--policy.path={run}", f"--dataset.root={data}", *extra]) == 2
    assert needle in capsys.readouterr().err


def test_missing_split_and_other_physics_are_refused(
    trained: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, run = trained
    tiny = write_navigation_dataset(tmp_path / "tiny", n_episodes=3, n_robots=4, n_frames=30)
    assert eval_main([f"--policy.path={run}", f"--dataset.root={tiny}"]) == 2
    assert "no episodes in split 'test'" in capsys.readouterr().err
    slow = write_navigation_dataset(
        tmp_path / "slow", n_episodes=10, n_robots=4, n_frames=30, physics=Physics(max_speed_mps=0.5)
    )
    assert eval_main([f"--policy.path={run}", f"--dataset.root={slow}"]) == 2
    assert "other physics than the dataset (max_speed_mps 1.0 vs 0.5)" in capsys.readouterr().err


def test_existing_output_is_kept_without_overwrite(
    trained: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data, run = trained
    out = tmp_path / "eval"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    args = [f"--policy.path={run}", f"--dataset.root={data}", "--episodes=1", f"--output_dir={out}"]
    assert eval_main(args) == 2
    assert "--overwrite" in capsys.readouterr().err and (out / "keep.txt").exists()
    assert eval_main([*args, "--overwrite"]) == 0
    assert (out / "metrics.json").exists() and not (out / "keep.txt").exists()
