"""Generate expert demonstrations: batched VMAS rollouts, quality filtering, deterministic from a seed.

Episodes are simulated in batches of ``batch_size`` environments. Batch ``j`` is seeded from
``(seed, j)`` alone, and kept episodes are taken in batch order, so the result depends only on the
arguments (not on the number of worker processes or their timing). Episodes that fail (a robot
farther than the tolerance from its goal at the end) or collide (two robots closer than ``2 r``, or
a robot inside the wall) are dropped and counted, and batches continue until the requested number
is kept, up to ``MAX_ATTEMPTS_FACTOR`` times as many simulated episodes.
"""

from __future__ import annotations

import concurrent.futures
import math
import multiprocessing
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from cilm_data.episode import Episode
from cilm_data.experts import EXPERTS, Expert, make_expert
from cilm_data.lerobot_io import DatasetInfo, check_output_dir, split_episodes, write_dataset
from cilm_data.physics import Physics
from cilm_data.schema import check_scenario
from cilm_data.simulate import simulate

DEFAULT_STEPS = {"navigation": 200, "passage": 300}
# At most this many times the requested episodes are simulated before giving up.
MAX_ATTEMPTS_FACTOR = 3


class GenerationError(ValueError):
    """The expert did not produce enough good episodes within the attempt budget (more steps may help)."""


@dataclass(frozen=True)
class GenerationConfig:
    """What to generate.

    Args:
        scenario: Scenario name (``schema.SCENARIOS``).
        n_robots: Team size, >= 1.
        episodes: Number of episodes to keep, >= 1.
        steps: Steps per episode ``K`` (episodes have ``K + 1`` frames), >= 2; ``None`` takes the
            paper's length for the scenario (navigation 200, passage 300).
        expert: Registered expert name (``experts.EXPERTS``) or an :class:`~cilm_data.experts.Expert`
            object (then generation runs in this process).
        seed: Seed of the whole generation.
        physics: The robot model.
        batch_size: Environments simulated together (capped at ``episodes``).
        workers: Processes simulating batches in parallel (1, or a request that fits one batch:
            in this process).
        goal_tolerance_m: Success radius around each goal, metres.
        device: Torch device of the simulation.
    """

    scenario: str = "navigation"
    n_robots: int = 6
    episodes: int = 100
    steps: int | None = None
    expert: str | Expert = "orca"
    seed: int = 0
    physics: Physics = field(default_factory=Physics)
    batch_size: int = 256
    workers: int = 1
    goal_tolerance_m: float = 0.25
    device: str = "cpu"

    def __post_init__(self) -> None:
        check_scenario(self.scenario)
        if self.steps is None:
            object.__setattr__(self, "steps", DEFAULT_STEPS[self.scenario])
        checks = (
            ("n_robots", self.n_robots, 1),
            ("episodes", self.episodes, 1),
            ("steps", self.steps, 2),
            ("batch_size", self.batch_size, 1),
            ("workers", self.workers, 1),
        )
        for name, value, minimum in checks:
            if not isinstance(value, int | np.integer) or value < minimum:
                raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
        if isinstance(self.expert, str):
            if self.expert not in EXPERTS:
                raise ValueError(f"unknown expert {self.expert!r}: choose one of {', '.join(EXPERTS)}")
        elif not callable(self.expert):
            raise ValueError(
                f"expert must be a registered name or an Expert, got {type(self.expert).__name__}"
            )
        elif self.workers > 1:
            raise ValueError(
                "an expert object runs in this process only; pass its registered name to use workers"
            )
        if self.goal_tolerance_m <= 0:
            raise ValueError(f"goal_tolerance_m must be > 0, got {self.goal_tolerance_m}")

    @property
    def expert_name(self) -> str:
        if isinstance(self.expert, str):
            return self.expert
        return str(getattr(self.expert, "name", type(self.expert).__name__))

    @property
    def envs_per_batch(self) -> int:
        return min(self.batch_size, self.episodes)

    @property
    def max_batches(self) -> int:
        return math.ceil(MAX_ATTEMPTS_FACTOR * self.episodes / self.envs_per_batch)


@dataclass
class GenerationSummary:
    """How a generation went, over the batches it used.

    Args:
        requested: Episodes asked for.
        kept: Episodes returned.
        simulated: Episodes simulated in the batches used.
        failed: Simulated episodes that missed a goal and did not collide.
        collided: Simulated episodes with a robot-robot overlap or a robot inside the wall.
        success_rate: Fraction of simulated episodes in which every robot reached its goal.
        min_separation_m: Smallest robot-robot centre distance over the kept episodes (``None``
            with one robot).
        median_min_separation_m: Median over kept episodes of their minimum separation.
        batches: Batches used.
        seconds: Wall time.
    """

    requested: int
    kept: int = 0
    simulated: int = 0
    failed: int = 0
    collided: int = 0
    success_rate: float = 0.0
    min_separation_m: float | None = None
    median_min_separation_m: float | None = None
    batches: int = 0
    seconds: float = 0.0

    @property
    def dropped(self) -> int:
        return self.failed + self.collided

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "dropped": self.dropped}


@dataclass
class _BatchResult:
    """One simulated batch: the episodes that passed and the counts of those that did not."""

    episodes: list[Episode]
    simulated: int
    succeeded: int
    failed: int
    collided: int
    kept_min_separation_m: list[float]


def batch_seed(seed: int, batch_index: int) -> int:
    """The VMAS seed of batch ``batch_index`` of a generation seeded with ``seed``."""
    return int(np.random.SeedSequence([seed, batch_index]).generate_state(1)[0])


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _run_batch(config: GenerationConfig, batch_index: int, expert: Expert | None = None) -> _BatchResult:
    if expert is None:
        expert = make_expert(config.expert, physics=config.physics)
    sim_seed = batch_seed(config.seed, batch_index)
    result = simulate(
        config.scenario,
        expert,
        n_robots=config.n_robots,
        steps=config.steps,
        num_envs=config.envs_per_batch,
        physics=config.physics,
        seed=sim_seed,
        goal_tolerance_m=config.goal_tolerance_m,
        device=config.device,
    )
    states = result.states.cpu().numpy()
    actions = result.actions.cpu().numpy()
    goals = result.goals.cpu().numpy()
    geometry = result.geometry.cpu().numpy()
    success = result.success.cpu().tolist()
    collided = result.collided.cpu().tolist()
    min_separation = result.min_separation_m.cpu().tolist()
    final_distance = result.final_distance_m.max(dim=-1).values.cpu().tolist()
    collisions = result.robot_collisions.cpu().tolist()
    penetration = result.max_obstacle_penetration_m.cpu().tolist()
    kept: list[Episode] = []
    for env in range(result.num_envs):
        if not success[env] or collided[env]:
            continue
        kept.append(
            Episode(
                states=states[env],
                goals=goals[env],
                actions=actions[env],
                scenario=config.scenario,
                geometry=geometry[env],
                metadata={
                    "source": "sim",
                    "expert": config.expert_name,
                    "seed": config.seed,
                    "batch": batch_index,
                    "env": env,
                    "batch_size": config.envs_per_batch,
                    "sim_seed": sim_seed,
                    "steps": config.steps,
                    "success": True,
                    "goal_tolerance_m": config.goal_tolerance_m,
                    "max_final_distance_m": final_distance[env],
                    "min_separation_m": _finite_or_none(min_separation[env]),
                    "robot_collisions": collisions[env],
                    "max_obstacle_penetration_m": penetration[env],
                },
            )
        )
    return _BatchResult(
        episodes=kept,
        simulated=result.num_envs,
        succeeded=sum(success),
        failed=sum(not s and not c for s, c in zip(success, collided, strict=True)),
        collided=sum(collided),
        kept_min_separation_m=[min_separation[ep.metadata["env"]] for ep in kept],
    )


def _init_worker() -> None:
    torch.set_num_threads(1)


class EpisodeStream:
    """The kept episodes of a generation, yielded in order as batches finish.

    Iterate once; :attr:`summary` is complete when iteration ends. Useful to write episodes while
    later batches are still simulating: ``write_dataset(stream, ..., total=len(stream))``.

    Raises (during iteration):
        GenerationError: The expert did not produce enough good episodes within the attempt budget.
    """

    def __init__(self, config: GenerationConfig, progress: bool = True):
        self.config = config
        self.progress = progress
        self.summary = GenerationSummary(requested=config.episodes)

    def __len__(self) -> int:
        return self.config.episodes

    def __iter__(self) -> Iterator[Episode]:
        config, summary = self.config, self.summary
        start = time.perf_counter()
        separations: list[float] = []
        succeeded = 0
        bar = tqdm(total=config.episodes, desc=f"generating {config.scenario}", disable=not self.progress)
        batches = self._batches()
        try:
            for result in batches:
                summary.batches += 1
                summary.simulated += result.simulated
                summary.failed += result.failed
                summary.collided += result.collided
                succeeded += result.succeeded
                take = result.episodes[: config.episodes - summary.kept]
                separations.extend(result.kept_min_separation_m[: len(take)])
                summary.kept += len(take)
                bar.update(len(take))
                bar.set_postfix(dropped=summary.dropped)
                yield from take
                if summary.kept >= config.episodes:
                    break
        finally:
            batches.close()
            bar.close()
            summary.seconds = time.perf_counter() - start
            summary.success_rate = succeeded / summary.simulated if summary.simulated else 0.0
            if separations and math.isfinite(min(separations)):
                summary.min_separation_m = float(min(separations))
                summary.median_min_separation_m = float(np.median(separations))
        if summary.kept < config.episodes:
            raise GenerationError(
                f"expert {config.expert_name!r} produced only {summary.kept} of {config.episodes} good "
                f"{config.scenario} episodes in {summary.simulated} attempts (success rate "
                f"{summary.success_rate:.2f}, {summary.collided} collided); try more --steps or another "
                "expert"
            )

    def _batches(self) -> Iterator[_BatchResult]:
        config = self.config
        # Starting worker processes costs seconds: not worth it when one batch is likely enough.
        if config.workers == 1 or config.episodes <= config.envs_per_batch:
            expert = config.expert if not isinstance(config.expert, str) else None
            torch_threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                for batch_index in range(config.max_batches):
                    yield _run_batch(config, batch_index, expert)
            finally:
                torch.set_num_threads(torch_threads)
            return
        yield from self._parallel_batches()

    def _parallel_batches(self) -> Iterator[_BatchResult]:
        config = self.config
        context = multiprocessing.get_context("spawn")
        pool = concurrent.futures.ProcessPoolExecutor(
            config.workers, mp_context=context, initializer=_init_worker
        )
        in_flight: deque[concurrent.futures.Future[_BatchResult]] = deque()
        next_batch, kept, simulated = 0, 0, 0

        def submit_needed() -> None:
            # Keep every worker busy, but only with batches that the yield so far says are needed.
            nonlocal next_batch
            rate = kept / simulated if simulated else 1.0
            expected = kept + rate * config.envs_per_batch * len(in_flight)
            while (
                len(in_flight) < config.workers
                and next_batch < config.max_batches
                and (expected < config.episodes or not in_flight)
            ):
                in_flight.append(pool.submit(_run_batch, config, next_batch))
                next_batch += 1
                expected += rate * config.envs_per_batch

        try:
            submit_needed()
            while in_flight:
                result = in_flight.popleft().result()
                kept += len(result.episodes)
                simulated += result.simulated
                # Refill before handing the batch on, so the workers simulate while it is written.
                submit_needed()
                yield result
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def generate(
    scenario: str,
    n_robots: int,
    episodes: int,
    steps: int | None = None,
    expert: str | Expert = "orca",
    seed: int = 0,
    physics: Physics | None = None,
    batch_size: int = 256,
    *,
    workers: int = 1,
    goal_tolerance_m: float = 0.25,
    device: str = "cpu",
    progress: bool = True,
) -> tuple[list[Episode], GenerationSummary]:
    """Generate ``episodes`` good demonstrations; see :class:`GenerationConfig` for the arguments."""
    config = GenerationConfig(
        scenario=scenario,
        n_robots=n_robots,
        episodes=episodes,
        steps=steps,
        expert=expert,
        seed=seed,
        physics=physics if physics is not None else Physics(),
        batch_size=batch_size,
        workers=workers,
        goal_tolerance_m=goal_tolerance_m,
        device=device,
    )
    stream = EpisodeStream(config, progress=progress)
    return list(stream), stream.summary


def write_generation(
    config: GenerationConfig,
    out: Path,
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
    repo_id: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> tuple[Path, GenerationSummary]:
    """Generate ``config`` and write it as a LeRobot dataset at ``out``, writing while batches simulate.

    The output folder is checked before anything is simulated, and only appears, complete, at
    the end. ``DatasetInfo.source`` records the expert, seed, steps and batch size.

    Returns:
        The dataset's absolute path and the generation summary.
    """
    out = check_output_dir(out, overwrite)
    split = split_episodes(config.episodes, split_fractions)
    source = {
        "kind": "sim",
        "expert": config.expert_name,
        "seed": config.seed,
        "steps": config.steps,
        "batch_size": config.envs_per_batch,
        "goal_tolerance_m": config.goal_tolerance_m,
    }
    info = DatasetInfo(config.scenario, config.n_robots, config.physics, split, source)
    stream = EpisodeStream(config, progress=progress)
    path = write_dataset(
        stream,
        out,
        info,
        repo_id=repo_id or f"local/{out.name}",
        overwrite=overwrite,
        progress=False,
        total=len(stream),
    )
    return path, stream.summary


def generate_dataset(
    scenario: str,
    n_robots: int,
    episodes: int,
    out: Path,
    *,
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
    repo_id: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    **generation: Any,
) -> Path:
    """Generate demonstrations and write them as a LeRobot dataset at ``out``; return its path.

    ``generation`` takes the other fields of :class:`GenerationConfig` (``steps``, ``expert``,
    ``seed``, ``physics``, ``batch_size``, ``workers``, ``goal_tolerance_m``, ``device``); the
    remaining arguments are those of :func:`write_generation`.
    """
    config = GenerationConfig(scenario=scenario, n_robots=n_robots, episodes=episodes, **generation)
    path, _ = write_generation(config, out, split_fractions, repo_id, overwrite, progress)
    return path
