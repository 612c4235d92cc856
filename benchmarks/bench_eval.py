"""Evaluation cost: 200 episodes of 200 steps with n = 12, and Fréchet per 300-point pair.

Two controllers: :class:`cilm_policy.evaluation.GoalController` (saturated PD to the goal), a
stand-in that costs almost nothing, so its figures are the evaluation's own overhead (the rollout
loop, the metrics and the Fréchet distances), and a freshly initialised LEMURS policy, the cost of
``cilm-eval`` itself. The demonstrations are the PD controller with other gains, rolled through the
robot model.

    python -m benchmarks.bench_eval [--episodes 200] [--robots 12] [--steps 200]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import similaritymeasures
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from cilm_data.episode import EpisodeBatch
from cilm_data.physics import Physics, step
from cilm_data.schema import ACTION, ACTION_DIM, GOAL_DIM, OBS_GOAL, OBS_STATE, STATE_DIM
from cilm_policy.configuration_lemurs import LEMURSConfig
from cilm_policy.evaluation import Controller, GoalController, evaluate
from cilm_policy.metrics import frechet_distance, frechet_distances
from cilm_policy.modeling_lemurs import LEMURSPolicy


def demonstrations(episodes: int, robots: int, steps: int, physics: Physics, seed: int = 0) -> EpisodeBatch:
    generator = torch.Generator().manual_seed(seed)
    half = physics.arena_half_size_m - 0.3
    states = torch.zeros(episodes, steps + 1, robots, 4)
    states[:, 0, :, :2] = (torch.rand(episodes, robots, 2, generator=generator) * 2 - 1) * half
    goals = (torch.rand(episodes, robots, 2, generator=generator) * 2 - 1) * half
    expert = GoalController(gain_pos=3.0, gain_vel=2.5)
    geometry = torch.zeros(episodes, 0)
    for k in range(steps):
        states[:, k + 1] = step(states[:, k], expert.actions(states[:, k], goals, geometry), physics)
    return EpisodeBatch(
        states=states,
        goals=goals,
        geometry=geometry,
        lengths=torch.full((episodes,), steps + 1, dtype=torch.int64),
        episode_index=torch.arange(episodes),
    )


def lemurs_policy(robots: int) -> LEMURSPolicy:
    features = {
        OBS_STATE: PolicyFeature(FeatureType.STATE, (robots, STATE_DIM)),
        OBS_GOAL: PolicyFeature(FeatureType.STATE, (robots, GOAL_DIM)),
    }
    outputs = {ACTION: PolicyFeature(FeatureType.ACTION, (robots, ACTION_DIM))}
    return LEMURSPolicy(LEMURSConfig(device="cpu", input_features=features, output_features=outputs)).eval()


def time_evaluation(
    controller: Controller, batch: EpisodeBatch, physics: Physics, sim: str, sigma: float
) -> tuple[float, float, dict]:
    started = time.perf_counter()
    result = evaluate(
        controller,
        batch,
        physics,
        sim,
        sigma,
        n_episodes=None,
        progress=False,
        scenario="navigation",
    )
    total = time.perf_counter() - started
    paths = [
        s[..., :2].permute(0, 2, 1, 3).reshape(-1, s.shape[1], 2) for s in (result.predicted, result.expert)
    ]
    started = time.perf_counter()
    frechet_distances(*paths)
    return total, time.perf_counter() - started, result.metrics


def time_frechet_pair(points: int, pairs: int, reference_pairs: int) -> tuple[float, float, float]:
    rng = np.random.default_rng(0)
    a = rng.normal(scale=0.05, size=(pairs, points, 2)).cumsum(axis=1)
    b = rng.normal(scale=0.05, size=(pairs, points, 2)).cumsum(axis=1)
    started = time.perf_counter()
    frechet_distance(a[0], b[0])  # compiles, or loads numba's on-disk cache
    first_call = time.perf_counter() - started
    started = time.perf_counter()
    ours = [frechet_distance(a[p], b[p]) for p in range(pairs)]
    numba_s = (time.perf_counter() - started) / pairs
    started = time.perf_counter()
    reference = [similaritymeasures.frechet_dist(a[p], b[p]) for p in range(reference_pairs)]
    reference_s = (time.perf_counter() - started) / reference_pairs
    worst = max(abs(x - y) for x, y in zip(ours, reference, strict=False))
    if worst > 1e-6:
        raise RuntimeError(f"numba and similaritymeasures Fréchet distances differ by {worst:.2e}")
    return first_call, numba_s, reference_s


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_eval", description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--robots", type=int, default=12)
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    physics = Physics()

    first_call, numba_s, reference_s = time_frechet_pair(points=300, pairs=500, reference_pairs=10)
    batch = demonstrations(args.episodes, args.robots, args.steps, physics)
    rows = []
    controllers = {"GoalController": GoalController(), "LEMURS": lemurs_policy(args.robots)}
    for name, controller in controllers.items():
        for sim, sigma in (("dynamics", 0.0), ("dynamics", 0.25), ("vmas", 0.0)):
            total, frechet_s, metrics = time_evaluation(controller, batch, physics, sim, sigma)
            rows.append((name, sim, sigma, total, frechet_s, metrics))

    pairs = args.episodes * args.robots
    print(
        f"Evaluation, {args.episodes} episodes x {args.steps} steps, n = {args.robots} ({pairs} Fréchet "
        f"pairs of {args.steps + 1} points), one thread\n"
    )
    print(
        "| controller | sim | σ (m) | total (s) | Fréchet (s) | Fréchet share | rest (s) | F (m) | n_comp |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, sim, sigma, total, frechet_s, metrics in rows:
        print(
            f"| {name} | {sim} | {sigma:g} | {total:.2f} | {frechet_s:.2f} | {frechet_s / total:.0%} "
            f"| {total - frechet_s:.2f} | {metrics['F']:.3f} | {metrics['n_comp']:.2f} |"
        )
    print(
        "\n(Fréchet: the same distances timed again on their own; rest: the rollout and the other metrics.)"
    )
    print("\nDiscrete Fréchet distance, one pair of 300-point 2-D paths (target <= 1 ms)\n")
    print("| implementation | time per pair (ms) |")
    print("|---|---|")
    print(f"| cilm numba kernel | {numba_s * 1e3:.3f} |")
    print(f"| similaritymeasures {similaritymeasures.__version__} | {reference_s * 1e3:.1f} |")
    print(
        f"\n(cilm kernel first call, JIT compile or cache load: {first_call:.2f} s; speed-up "
        f"{reference_s / numba_s:.0f}x; values agree to 1e-6)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
