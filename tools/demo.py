"""``make demo``: the whole pipeline on built-in defaults, in a few minutes on a laptop CPU.

1. generate a small navigation dataset (n = 6, ORCA expert) with VMAS;
2. train LEMURS with the baby-steps curriculum;
3. evaluate on the test episodes, closed loop in VMAS, with the paper's metrics;
4. plot, and print where the table and the plots are.

Every run writes a new folder under ``outputs/demo/``; nothing earlier is overwritten.
"""

from __future__ import annotations

import datetime as dt
import sys
import time
from pathlib import Path

from tools.cli import run

N_ROBOTS = 6
EPISODES = 150  # 120 train, 15 validation, 15 test
EPISODE_STEPS = 200
TRAIN_STEPS = 400
CURRICULUM_EVERY = 15  # steps per horizon increment: K_e grows 5 -> 31
K_MAX = 31


def main(argv: list[str] | None = None) -> int:
    def body() -> None:
        import torch

        from cilm_data.generate import generate_dataset
        from cilm_data.lerobot_io import read_dataset
        from cilm_policy.checkpoint import load_policy, resolve_checkpoint
        from cilm_policy.configuration_lemurs import LEMURSConfig
        from cilm_policy.evaluation import evaluate
        from cilm_policy.plots import plot_evaluation, plot_training_curves
        from cilm_policy.training import DatasetArgs, TrainConfig, read_train_log, train

        torch.set_num_threads(1)
        started = time.perf_counter()
        out = Path("outputs") / "demo" / dt.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
        print(f"[1/4] generating {EPISODES} navigation demonstrations, n = {N_ROBOTS}")
        data_root = generate_dataset(
            scenario="navigation",
            n_robots=N_ROBOTS,
            episodes=EPISODES,
            steps=EPISODE_STEPS,
            expert="orca",
            seed=0,
            out=out / "dataset",
            workers=2,
        )
        print(f"[2/4] training LEMURS for {TRAIN_STEPS} steps with the curriculum")
        cfg = TrainConfig(
            dataset=DatasetArgs(root=str(data_root)),
            policy=LEMURSConfig(device="cpu", curriculum="baby_steps", c_n=CURRICULUM_EVERY, k_max=K_MAX),
            output_dir=out / "train",
            steps=TRAIN_STEPS,
            batch_size=100,
            eval_freq=50,
            log_freq=25,
            save_freq=200,
        )
        train(cfg)

        print("[3/4] evaluating the last checkpoint on the test episodes, closed loop in VMAS")
        data = read_dataset(data_root)
        ref = resolve_checkpoint(str(out / "train"), "last")
        policy = load_policy(ref, data.info.physics)
        result = evaluate(
            policy,
            data.batch("test"),
            data.info.physics,
            sim="vmas",
            sigma=0.0,
            n_episodes=None,
            scenario="navigation",
        )
        table = result.to_markdown(title=f"{ref.describe()}, navigation n = {N_ROBOTS}, test split")
        (out / "metrics.md").write_text(table + "\n")
        result.to_json(out / "metrics.json")

        print("[4/4] plotting")
        plot_evaluation(result, out / "trajectories.png")
        curves = {"curriculum": [r for r in read_train_log(out / "train") if "val_L" in r]}
        plot_training_curves(curves, out / "training_curves.png")
        print()
        print(table)
        print()
        print(f"demo finished in {time.perf_counter() - started:.0f} s")
        print(f"  table:  {out / 'metrics.md'}")
        print(f"  plots:  {out / 'trajectories.png'}, {out / 'training_curves.png'}")
        print(f"  policy: {ref.path}")

    return run("cilm-demo", body)


if __name__ == "__main__":
    sys.exit(main())
