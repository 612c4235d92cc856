"""Stock ``lerobot-train`` trains LEMURS offline on CPU, checkpoints it and resumes the curriculum."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file
from synthetic import write_navigation_dataset

from cilm_data.lerobot_io import read_dataset
from cilm_data.sampling import WindowSampler
from cilm_policy import LEMURSPolicy

LEROBOT_TRAIN = Path(sys.executable).with_name("lerobot-train")
HORIZON_CHECK = 6


def run_lerobot_train(tmp_path: Path, *args: str) -> str:
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_LEROBOT_HOME": str(tmp_path / "lerobot_home"),
        "HF_DATASETS_CACHE": str(tmp_path / "datasets_cache"),
        "TMPDIR": str(tmp_path / "tmp"),
        # LEMURS is thousands of tiny operations: more threads than cores only adds contention.
        "OMP_NUM_THREADS": "1",
    }
    (tmp_path / "tmp").mkdir(exist_ok=True)
    result = subprocess.run(
        [str(LEROBOT_TRAIN), *args], env=env, capture_output=True, text=True, timeout=240, check=False
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result.stdout + result.stderr


def logged(output: str, name: str) -> dict[int, float]:
    """``{step: value}`` of one metric from lerobot-train's log lines."""
    return {
        int(step): float(value) for step, value in re.findall(rf"step:(\d+) .*?\b{name}:([-0-9.e]+)", output)
    }


def window_loss(policy: LEMURSPolicy, dataset_root: Path) -> float:
    """The policy's own loss on fixed windows of every episode (starts every 5 frames)."""
    episodes = read_dataset(dataset_root).batch()
    sampler = WindowSampler(episodes)
    starts = torch.arange(0, int(episodes.lengths.min()) - HORIZON_CHECK, 5)
    rows = torch.arange(len(episodes)).repeat_interleave(len(starts))
    window = sampler.windows(rows, starts.repeat(len(episodes)), HORIZON_CHECK)
    with torch.no_grad():
        loss, _ = policy.loss_on_window(window.states, window.goals, window.geometry, HORIZON_CHECK)
    return loss.item()


def test_lerobot_train_trains_checkpoints_and_resumes_lemurs(tmp_path):
    dataset_root = write_navigation_dataset(tmp_path / "data", n_episodes=20, n_robots=4, n_frames=40)
    out = tmp_path / "out"
    common = ["--log_freq=1", "--save_freq=10"]
    first = run_lerobot_train(
        tmp_path,
        "--policy.discover_packages_path=cilm_policy",
        "--policy.type=lemurs",
        "--dataset.repo_id=local/synthetic",
        f"--dataset.root={dataset_root}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--steps=20",
        "--wandb.enable=false",
        "--num_workers=0",
        "--batch_size=16",
        f"--output_dir={out}",
        "--policy.k_start=3",
        "--policy.c_n=10",
        f"--policy.k_max={HORIZON_CHECK}",
        *common,
    )
    horizons = logged(first, "horizon")
    assert horizons[1] == 3 and horizons[10] == 3 and horizons[11] == 4 and horizons[20] == 4

    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    after_20 = LEMURSPolicy.from_pretrained(checkpoint, strict=True)
    assert int(after_20.curriculum_step) == 20 and after_20.current_horizon == 5

    resumed = run_lerobot_train(
        tmp_path,
        "--policy.discover_packages_path=cilm_policy",
        f"--config_path={checkpoint / 'train_config.json'}",
        "--resume=true",
        "--steps=30",
        *common,
    )
    losses = logged(resumed, "loss")
    assert min(losses) == 21 and max(losses) == 30
    assert logged(resumed, "horizon")[21] == 5

    last = out / "checkpoints" / "000030"
    assert json.loads((last / "training_state" / "training_step.json").read_text())["step"] == 30
    weights = load_file(last / "pretrained_model" / "model.safetensors")
    assert int(weights["curriculum_step"]) == 30
    after_30 = LEMURSPolicy.from_pretrained(last / "pretrained_model", strict=True)
    assert after_30.current_horizon == HORIZON_CHECK

    # Training lowers the policy's own loss on fixed windows, at the largest horizon trained.
    after_10 = LEMURSPolicy.from_pretrained(out / "checkpoints" / "000010" / "pretrained_model", strict=True)
    losses_at = [window_loss(policy, dataset_root) for policy in (after_10, after_20, after_30)]
    assert losses_at[2] < losses_at[1] < losses_at[0], losses_at
