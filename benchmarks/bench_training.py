"""Training throughput of LEMURS: forward + backward + Adam on windows, one thread.

One training step rolls the policy out for ``K_e`` steps from ``B`` demonstrated windows and
backpropagates the loss through the closed loop; its work is ``B * n * K_e`` robot-steps. The
demonstrations are a saturated PD controller to random goals in the 5 x 5 m arena, so that
neighbourhoods (1 m radius) are as sparse as in navigation data.

Both the ``fast`` (closed-form energy gradient) and ``exact`` (double backward through the
attention) paths are measured in the same run.

    python -m benchmarks.bench_training [--batch 100] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from cilm_data.physics import Physics, step
from cilm_data.schema import ACTION, OBS_GOAL, OBS_STATE
from cilm_policy import LEMURSConfig, LEMURSPolicy
from cilm_policy.curriculum import BabySteps


def demonstrations(
    batch: int, robots: int, frames: int, physics: Physics, seed: int
) -> tuple[torch.Tensor, ...]:
    """``(B, frames, n, 4)`` PD-to-goal trajectories and their ``(B, n, 2)`` goals."""
    generator = torch.Generator().manual_seed(seed)
    half = physics.arena_half_size_m - 0.2
    states = torch.zeros(batch, robots, 4)
    states[..., :2] = (torch.rand(batch, robots, 2, generator=generator) * 2 - 1) * half
    goals = (torch.rand(batch, robots, 2, generator=generator) * 2 - 1) * half
    trajectory = [states]
    for _ in range(frames - 1):
        accel = 2.0 * (goals - states[..., :2]) - 2.5 * states[..., 2:]
        states = step(states, accel, physics)
        trajectory.append(states)
    return torch.stack(trajectory, dim=1), goals


def make_policy(robots: int, energy_gradient: str) -> LEMURSPolicy:
    features = {
        "input_features": {
            OBS_STATE: PolicyFeature(FeatureType.STATE, (robots, 4)),
            OBS_GOAL: PolicyFeature(FeatureType.STATE, (robots, 2)),
        },
        "output_features": {ACTION: PolicyFeature(FeatureType.ACTION, (robots, 2))},
    }
    torch.manual_seed(0)
    return LEMURSPolicy(LEMURSConfig(device="cpu", energy_gradient=energy_gradient, **features))


def time_training_step(policy: LEMURSPolicy, batch: int, horizon: int, repeats: int) -> tuple[float, float]:
    """Median wall-clock and CPU seconds of one forward + backward + Adam step."""
    physics = policy.physics
    states, goals = demonstrations(batch, policy.config.n_robots, horizon + 1, physics, seed=horizon)
    geometry = states.new_zeros(batch, 0)
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    walls, cpus = [], []
    for attempt in range(repeats + 1):
        wall, cpu = time.perf_counter(), time.process_time()
        loss, _ = policy.loss_on_window(states, goals, geometry, horizon)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if attempt:  # the first step warms up allocators and caches
            walls.append(time.perf_counter() - wall)
            cpus.append(time.process_time() - cpu)
    return statistics.median(walls), statistics.median(cpus)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_training", description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)

    print(
        f"LEMURS training step (forward + backward + Adam), batch {args.batch}, one thread; "
        "median of the steps, wall clock (CPU time in brackets)\n"
    )
    print("| n | K_e | gradient | step (ms) | robot-steps/s |")
    print("|---|---|---|---|---|")
    results = {}
    for robots, horizon, mode in [(6, 20, "fast"), (6, 20, "exact")] + [
        (robots, horizon, "fast")
        for robots in (6, 12)
        for horizon in (5, 20, 38)
        if (robots, horizon) != (6, 20)
    ]:
        wall, cpu = time_training_step(make_policy(robots, mode), args.batch, horizon, args.repeats)
        work = args.batch * robots * horizon
        results[(robots, horizon, mode)] = wall
        print(
            f"| {robots} | {horizon} | {mode} | {wall * 1e3:.0f} ({cpu * 1e3:.0f}) "
            f"| {work / wall:,.0f} ({work / cpu:,.0f}) |"
        )
    ratio = results[(6, 20, "exact")] / results[(6, 20, "fast")]
    print(
        f"\nfast / exact speed-up at n = 6, K_e = 20: {ratio:.1f}x (target >= 5x); "
        f"fast throughput target >= 55,000 robot-steps/s"
    )
    print_paper_projection(results)
    return 0


def print_paper_projection(results: dict[tuple[int, int, str], float]) -> None:
    """Project the training time of the paper-scale Table I from the measured step times.

    Each run is 5000 steps; the curriculum's step at ``K_e`` costs the measured time interpolated
    linearly in ``K_e`` (5, 20, 38), the baseline's is the ``K_e = 5`` time. The 24 rows are 2
    scenarios x 3 sigmas x (curriculum, baseline) per team size, two runs at once.
    """
    measured = (5, 20, 38)
    schedule = BabySteps(k_start=5, c_k=1, c_n=150, k_max=40)
    print("\nProjected paper-scale Table I training (5000 steps a run, batch 100, two runs at once)\n")
    print("| n | curriculum run (min) | baseline run (min) | 12 runs (h, one core) |")
    print("|---|---|---|---|")
    total_hours = 0.0
    for robots in (6, 12):
        times = torch.tensor([results[(robots, k, "fast")] for k in measured], dtype=torch.float64)
        horizons = torch.tensor([schedule.horizon(step) for step in range(5000)], dtype=torch.float64)
        slopes = (times[1:] - times[:-1]) / torch.tensor(measured[1:]).sub(torch.tensor(measured[:-1]))
        segment = (horizons >= measured[1]).long()
        per_step = times[segment] + slopes[segment] * (
            horizons - torch.tensor(measured, dtype=torch.float64)[segment]
        )
        curriculum_s, baseline_s = float(per_step.sum()), 5000 * results[(robots, 5, "fast")]
        hours = 2 * 3 * (curriculum_s + baseline_s) / 3600
        total_hours += hours
        print(f"| {robots} | {curriculum_s / 60:.1f} | {baseline_s / 60:.1f} | {hours:.2f} |")
    print(
        f"\nall 24 rows: {total_hours / 2:.2f} h of wall clock on two cores (target <= 8 h), before data "
        "generation (bench_generation) and evaluation (bench_eval)"
    )


if __name__ == "__main__":
    raise SystemExit(main())
