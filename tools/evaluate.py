"""``cilm-eval``: the paper's metrics for a LEMURS checkpoint on held-out episodes, plus plots.

Example::

    cilm-eval --policy.path=outputs/train/nav6 --dataset.root=outputs/data/navigation_n6 \\
        --split test --episodes 200 --sigma 0 --sim vmas --output_dir outputs/eval/nav6
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tools.cli import run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cilm-eval", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--policy.path", dest="policy_path", required=True, help="run folder, checkpoint or Hub id"
    )
    parser.add_argument("--checkpoint", choices=("last", "best"), default="last", help="for a run folder")
    parser.add_argument("--dataset.root", dest="dataset_root", required=True, help="a cilm dataset folder")
    parser.add_argument("--dataset.repo_id", dest="dataset_repo_id", default="local/cilm")
    parser.add_argument("--split", default="test", help="episodes to evaluate on (default test)")
    parser.add_argument(
        "--episodes", type=int, default=200, help="first N episodes of the split (default 200)"
    )
    parser.add_argument(
        "--sigma", type=float, default=None, help="observation noise std, metres (default: trained)"
    )
    parser.add_argument("--sim", choices=("dynamics", "vmas"), default="dynamics")
    parser.add_argument("--tolerance", type=float, default=0.25, help="goal tolerance for n_comp, metres")
    parser.add_argument("--seed", type=int, default=0, help="seeds the observation noise")
    parser.add_argument(
        "--output_dir", type=Path, default=None, help="writes metrics.json, metrics.md, plots"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --output_dir")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> None:
        from cilm_data.lerobot_io import atomic_output_dir, check_output_dir, read_dataset
        from cilm_policy.checkpoint import load_policy, resolve_checkpoint
        from cilm_policy.evaluation import evaluate
        from cilm_policy.plots import plot_evaluation

        if args.sigma is not None and args.sigma < 0:
            raise ValueError(f"--sigma must be >= 0 (a standard deviation in metres), got {args.sigma}")
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        if args.tolerance <= 0:
            raise ValueError(f"--tolerance must be > 0 metres, got {args.tolerance}")
        if args.output_dir is not None:
            check_output_dir(args.output_dir, args.overwrite)
        data = read_dataset(Path(args.dataset_root), args.dataset_repo_id)
        episodes = data.batch(args.split)
        ref = resolve_checkpoint(args.policy_path, args.checkpoint)
        policy = load_policy(ref, data.info.physics)
        sigma = policy.config.obs_noise_sigma if args.sigma is None else args.sigma
        result = evaluate(
            policy,
            episodes,
            data.info.physics,
            sim=args.sim,
            sigma=sigma,
            tolerance_m=args.tolerance,
            n_episodes=args.episodes,
            seed=args.seed,
            scenario=data.info.scenario,
        )
        table = result.to_markdown(title=f"{ref.describe()} on {data.root} ({args.split})")
        print(table)
        if args.output_dir is None:
            return
        with atomic_output_dir(args.output_dir, args.overwrite) as tmp:
            tmp.mkdir(parents=True)
            result.to_json(tmp / "metrics.json")
            payload = json.loads((tmp / "metrics.json").read_text())
            payload["checkpoint"] = {"path": ref.path, "which": ref.which, "step": ref.step}
            payload["dataset"] = str(data.root)
            (tmp / "metrics.json").write_text(json.dumps(payload, indent=2))
            (tmp / "metrics.md").write_text(table + "\n")
            plot_evaluation(result, tmp / "trajectories.png")
        print(f"cilm-eval: wrote {args.output_dir}/metrics.json, metrics.md and trajectories.png")

    return run("cilm-eval", body)


if __name__ == "__main__":
    sys.exit(main())
