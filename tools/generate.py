"""``cilm-generate``: simulate expert demonstrations in VMAS and write them as a LeRobot dataset.

Example::

    cilm-generate --scenario passage --n-robots 12 --episodes 5000 --out data/passage12

Defaults follow the paper: navigation, 6 robots, 200 steps (300 for passage), T = 0.05 s.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from cilm_data.experts import EXPERTS
from cilm_data.generate import DEFAULT_STEPS, GenerationConfig, write_generation
from cilm_data.physics import Physics
from cilm_data.schema import SCENARIOS
from tools.cli import run

PROG = "cilm-generate"


class _Parser(argparse.ArgumentParser):
    """Reports a usage error as one ``ValueError`` line instead of usage text and ``SystemExit``."""

    def error(self, message: str) -> None:
        raise ValueError(message)


def _split(text: str) -> tuple[float, float, float]:
    try:
        parts = tuple(float(p) for p in text.split(","))
    except ValueError:
        parts = ()
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(
            f"expected three comma-separated fractions like 0.8,0.1,0.1, got {text!r}"
        )
    return parts


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG, description="Simulate expert demonstrations in VMAS and write them as a LeRobot dataset."
    )
    parser.add_argument(
        "--scenario", default="navigation", help=f"one of {', '.join(SCENARIOS)} (default navigation)"
    )
    parser.add_argument("--n-robots", type=int, default=6, help="team size n (default 6)")
    parser.add_argument("--episodes", type=int, default=100, help="episodes to keep, L (default 100)")
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="steps per episode K (default: " + ", ".join(f"{s} {k}" for s, k in DEFAULT_STEPS.items()) + ")",
    )
    parser.add_argument("--expert", default="orca", help=f"one of {', '.join(EXPERTS)} (default orca)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the whole generation (default 0)")
    parser.add_argument("--out", required=True, help="dataset folder to create")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    parser.add_argument(
        "--split", type=_split, default=(0.8, 0.1, 0.1), help="train,val,test fractions (default 0.8,0.1,0.1)"
    )
    parser.add_argument(
        "--batch-size", type=int, default=256, help="environments simulated together (default 256)"
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="processes simulating in parallel while this one writes (default: up to 2)",
    )
    parser.add_argument(
        "--repo-id", default=None, help="id recorded by lerobot (default local/<out folder name>)"
    )
    parser.add_argument("--device", default="cpu", help="torch device of the simulation (default cpu)")
    return parser


def generate_command(args: argparse.Namespace) -> int:
    if args.scenario not in SCENARIOS:
        raise ValueError(f"unknown --scenario {args.scenario!r}: choose one of {', '.join(SCENARIOS)}")
    for flag, value, minimum in (("--n-robots", args.n_robots, 1), ("--episodes", args.episodes, 1)):
        if value < minimum:
            raise ValueError(f"{flag} must be >= {minimum}, got {value}")
    if args.steps is not None and args.steps < 2:
        raise ValueError(f"--steps must be >= 2, got {args.steps}")
    config = GenerationConfig(
        scenario=args.scenario,
        n_robots=args.n_robots,
        episodes=args.episodes,
        steps=args.steps,
        expert=args.expert,
        seed=args.seed,
        physics=Physics(),
        batch_size=args.batch_size,
        workers=args.workers,
        device=args.device,
    )
    start = time.perf_counter()
    path, summary = write_generation(config, args.out, args.split, args.repo_id, args.overwrite)
    seconds = time.perf_counter() - start
    separation = (
        "n/a (one robot)" if summary.min_separation_m is None else f"{summary.min_separation_m:.3f} m"
    )
    print(
        f"{PROG}: kept {summary.kept} {config.scenario} episodes (n={config.n_robots}, K={config.steps}, "
        f"expert {config.expert_name}), dropped {summary.dropped} "
        f"({summary.failed} failed, {summary.collided} collided) of {summary.simulated} simulated"
    )
    print(f"{PROG}: success rate {summary.success_rate:.3f}, minimum separation {separation}")
    print(f"{PROG}: took {seconds:.1f} s ({summary.kept / seconds:.1f} episodes/s)")
    print(f"{PROG}: dataset at {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run(PROG, lambda: generate_command(build_parser().parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())
