"""Generation speed (simulate + write a LeRobot dataset) and expert quality.

Speed: generating and writing ``--episodes`` (5000) navigation episodes, n = 12, K = 200, with the
default ORCA expert, the way ``cilm-generate`` does it (``--workers`` processes simulate while this
one writes). Target: <= 3 min on a 2-core CPU.

Quality: ``--quality-episodes`` (256) episodes per setting, simulated with contacts; success means
every robot within 0.25 m of its goal at the last frame. Targets (ORCA): navigation n = 6 and
n = 12 >= 0.99, passage (K = 300) n = 6 >= 0.98 and n = 12 >= 0.85; kept episodes (successful and
without overlap) never have overlapping robots.

    python -m benchmarks.bench_generation [--episodes 5000] [--quality-episodes 256] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

import torch

from cilm_data.experts import EXPERTS, make_expert
from cilm_data.generate import DEFAULT_STEPS, GenerationConfig, write_generation
from cilm_data.physics import Physics
from cilm_data.simulate import simulate

QUALITY_SETTINGS = (("navigation", 6), ("navigation", 12), ("passage", 6), ("passage", 12))
TARGETS = {("navigation", 6): 0.99, ("navigation", 12): 0.99, ("passage", 6): 0.98, ("passage", 12): 0.85}


def cpu_seconds() -> float:
    """CPU time of this process and of its finished children."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def bench_speed(episodes: int, workers: int) -> None:
    config = GenerationConfig("navigation", 12, episodes, steps=200, expert="orca", seed=0, workers=workers)
    with tempfile.TemporaryDirectory() as tmp:
        wall, cpu = time.perf_counter(), cpu_seconds()
        path, summary = write_generation(config, Path(tmp) / "nav12", progress=False)
        wall, cpu = time.perf_counter() - wall, cpu_seconds() - cpu
        size_mb = sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 2**20
    print(
        "| episodes | n | K | workers | wall (s) | CPU (s) | episodes/s | dropped | dataset (MB) | target |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    verdict = "ok" if wall * 5000 / episodes <= 180 else "MISSED"
    print(
        f"| {summary.kept} | 12 | 200 | {workers} | {wall:.1f} | {cpu:.1f} | {summary.kept / wall:.1f} | "
        f"{summary.dropped} | {size_mb:.0f} | <= 180 s per 5000 ({verdict}, {wall * 5000 / episodes:.0f} s) |"
    )


def bench_quality(episodes: int, experts: list[str]) -> None:
    physics = Physics()
    print(
        "| scenario | n | K | expert | success (all robots) | robot success | overlap, all | overlap, kept "
        "| kept | median min sep (m) | env-steps/s | target |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for expert in experts:
        for scenario, n in QUALITY_SETTINGS:
            steps = DEFAULT_STEPS[scenario]
            start = time.perf_counter()
            result = simulate(
                scenario, make_expert(expert, physics=physics), n, steps, episodes, physics, seed=0
            )
            seconds = time.perf_counter() - start
            positions = result.states[..., :2]
            pairs = torch.triu_indices(n, n, offset=1)
            separation = torch.linalg.vector_norm(
                positions[:, :, pairs[0]] - positions[:, :, pairs[1]], dim=-1
            )
            overlap = (separation < 2 * physics.robot_radius_m).flatten(1).any(dim=1)
            kept = result.success & ~result.collided
            success = result.success.float().mean().item()
            target = TARGETS[(scenario, n)]
            verdict = f">= {target} ({'ok' if success >= target else 'MISSED'})" if expert == "orca" else "-"
            print(
                f"| {scenario} | {n} | {steps} | {expert} | {success:.3f} | "
                f"{(result.final_distance_m <= 0.25).float().mean():.3f} | {overlap.float().mean():.3f} | "
                f"{overlap[kept].float().mean().nan_to_num(0.0):.3f} | {kept.float().mean():.3f} | "
                f"{result.min_separation_m.median():.3f} | {episodes * steps / seconds:.0f} | {verdict} |"
            )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--episodes", type=int, default=5000, help="episodes for the speed run (default 5000)"
    )
    parser.add_argument("--quality-episodes", type=int, default=256, help="episodes per quality setting")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--experts", nargs="+", default=["orca"], choices=list(EXPERTS))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print("### Generation speed (generate + write, navigation)\n")
    bench_speed(args.episodes, args.workers)
    print(f"\n### Expert quality ({args.quality_episodes} episodes each, contacts on)\n")
    bench_quality(args.quality_episodes, args.experts)


if __name__ == "__main__":
    main()
