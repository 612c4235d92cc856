"""Reproduce the paper's Table I and Figures 2-4 at a chosen scale.

The 24 rows are {navigation, passage} x n in {6, 12} x sigma in {0, 0.1, 0.25} x {curriculum, fixed
K = 5}. One dataset per scenario and team size is generated (shared across sigma, as in the paper),
then every row is trained and evaluated; two runs go at once, one per core. A row whose
``metrics.json`` exists is skipped, so an interrupted experiment resumes where it stopped.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

SCENARIO_ROWS = (("navigation", 6), ("navigation", 12), ("passage", 6), ("passage", 12))
SIGMAS = (0.0, 0.1, 0.25)
FIG4_EVAL_SIGMA = 0.25
# Every row's last checkpoint and its best one on the full-horizon validation loss are evaluated.
CHECKPOINTS = ("last", "best")
METRICS = ("L", "E_pos", "F", "n_comp")

# The paper's Table I: (scenario, n, sigma, curriculum) -> (L, E_pos, F, n_comp).
PAPER_TABLE1: dict[tuple[str, int, float, bool], tuple[float, float, float, float]] = {
    ("navigation", 6, 0.0, False): (0.071, 0.373, 0.391, 1.005),
    ("navigation", 6, 0.0, True): (0.055, 0.314, 0.366, 1.485),
    ("navigation", 6, 0.1, False): (0.067, 0.388, 0.402, 2.925),
    ("navigation", 6, 0.1, True): (0.056, 0.328, 0.378, 3.825),
    ("navigation", 6, 0.25, False): (0.072, 0.383, 0.397, 5.405),
    ("navigation", 6, 0.25, True): (0.059, 0.333, 0.385, 5.740),
    ("navigation", 12, 0.0, False): (0.054, 0.343, 0.388, 2.020),
    ("navigation", 12, 0.0, True): (0.041, 0.280, 0.353, 3.275),
    ("navigation", 12, 0.1, False): (0.049, 0.328, 0.383, 6.605),
    ("navigation", 12, 0.1, True): (0.040, 0.276, 0.345, 8.375),
    ("navigation", 12, 0.25, False): (0.050, 0.328, 0.383, 10.920),
    ("navigation", 12, 0.25, True): (0.041, 0.279, 0.347, 11.695),
    ("passage", 6, 0.0, False): (0.225, 0.666, 1.050, 0.345),
    ("passage", 6, 0.0, True): (0.101, 0.441, 0.621, 0.865),
    ("passage", 6, 0.1, False): (0.247, 0.688, 1.060, 1.025),
    ("passage", 6, 0.1, True): (0.191, 0.564, 0.912, 2.365),
    ("passage", 6, 0.25, False): (0.230, 0.650, 1.018, 2.375),
    ("passage", 6, 0.25, True): (0.223, 0.613, 0.955, 3.315),
    ("passage", 12, 0.0, False): (0.244, 0.731, 1.162, 0.155),
    ("passage", 12, 0.0, True): (0.187, 0.623, 0.920, 0.430),
    ("passage", 12, 0.1, False): (0.305, 0.834, 1.372, 0.280),
    ("passage", 12, 0.1, True): (0.126, 0.493, 0.703, 2.745),
    ("passage", 12, 0.25, False): (0.197, 0.662, 1.024, 1.395),
    ("passage", 12, 0.25, True): (0.150, 0.542, 0.793, 4.185),
}


@dataclass(frozen=True)
class Scale:
    """Sizes of one experiment scale.

    Args:
        train_episodes: Training demonstrations per dataset (the paper's L).
        val_episodes: Validation demonstrations (fixed set for the full-horizon loss).
        test_episodes: Test demonstrations evaluated per row.
        frames: Steps K per episode for navigation and passage.
        steps: Optimizer steps per run (the paper's E).
        batch_size: Windows per step.
        c_n: Steps between curriculum increments (the paper's c_N = 150 over E = 5000).
        k_max: Largest curriculum horizon.
        eval_freq: Steps between validation losses (the curves of Fig. 3).
        sim: Simulator of the test rollouts, ``vmas`` (closed loop, contacts) or ``dynamics``.
    """

    train_episodes: int
    val_episodes: int
    test_episodes: int
    frames: tuple[int, int]
    steps: int
    batch_size: int
    c_n: int
    k_max: int
    eval_freq: int
    sim: str

    def episode_steps(self, scenario: str) -> int:
        return self.frames[0] if scenario == "navigation" else self.frames[1]


SCALES = {
    "smoke": Scale(8, 2, 2, (200, 300), 6, 8, 2, 8, 3, "dynamics"),
    "quick": Scale(400, 40, 100, (200, 300), 800, 100, 24, 38, 100, "vmas"),
    "paper": Scale(5000, 200, 200, (200, 300), 5000, 100, 150, 40, 50, "vmas"),
}


@dataclass(frozen=True)
class Row:
    scenario: str
    n_robots: int
    sigma: float
    curriculum: bool

    @property
    def name(self) -> str:
        return f"{self.scenario}_n{self.n_robots}_sigma{self.sigma:g}_{'cl' if self.curriculum else 'fixed5'}"


def all_rows() -> list[Row]:
    return [
        Row(scenario, n, sigma, curriculum)
        for scenario, n in SCENARIO_ROWS
        for sigma in SIGMAS
        for curriculum in (False, True)
    ]


def dataset_dir(out: Path, scenario: str, n_robots: int) -> Path:
    return out / "data" / f"{scenario}_n{n_robots}"


def ensure_dataset(out: Path, scenario: str, n_robots: int, scale: Scale, seed: int) -> Path:
    """Generate the dataset of ``scenario`` and ``n_robots`` unless a complete one exists."""
    from cilm_data.generate import generate_dataset

    root = dataset_dir(out, scenario, n_robots)
    if (root / "meta" / "cilm.json").exists():
        return root
    total = scale.train_episodes + scale.val_episodes + scale.test_episodes
    generate_dataset(
        scenario=scenario,
        n_robots=n_robots,
        episodes=total,
        steps=scale.episode_steps(scenario),
        expert="orca",
        seed=seed,
        out=root,
        split_fractions=(
            scale.train_episodes / total,
            scale.val_episodes / total,
            scale.test_episodes / total,
        ),
        workers=2,
        progress=False,
    )
    return root


def _train_row(row: Row, out: Path, scale: Scale, seed: int) -> float:
    """Train ``row`` unless its run already reached the scale's last step; returns training seconds."""
    from cilm_policy.checkpoint import resolve_checkpoint
    from cilm_policy.configuration_lemurs import LEMURSConfig
    from cilm_policy.training import DatasetArgs, TrainConfig, train

    run_dir = out / "runs" / row.name
    timing = run_dir / "train_seconds.json"
    if timing.exists() and resolve_checkpoint(str(run_dir / "train"), "last").step == scale.steps:
        return json.loads(timing.read_text())["seconds"]
    started = time.perf_counter()
    policy_cfg = LEMURSConfig(
        device="cpu",
        obs_noise_sigma=row.sigma,
        curriculum="baby_steps" if row.curriculum else "fixed",
        c_n=scale.c_n,
        k_max=scale.k_max,
    )
    cfg = TrainConfig(
        dataset=DatasetArgs(root=str(dataset_dir(out, row.scenario, row.n_robots))),
        policy=policy_cfg,
        output_dir=run_dir / "train",
        steps=scale.steps,
        batch_size=scale.batch_size,
        seed=seed,
        overwrite=True,
        eval_freq=scale.eval_freq,
        log_freq=max(1, scale.eval_freq),
        save_freq=scale.steps,
    )
    train(cfg)
    seconds = time.perf_counter() - started
    timing.write_text(json.dumps({"seconds": seconds}))
    return seconds


def _run_row(row: Row, out: Path, scale: Scale, seed: int) -> dict[str, Any]:
    """Train one row (unless trained), evaluate its last and best checkpoints; returns its record.

    Each checkpoint is evaluated at the row's own sigma and at ``FIG4_EVAL_SIGMA`` (Fig. 4).
    """
    import torch

    torch.set_num_threads(1)
    from cilm_data.lerobot_io import read_dataset
    from cilm_policy.checkpoint import load_policy, resolve_checkpoint
    from cilm_policy.evaluation import evaluate
    from cilm_policy.plots import plot_evaluation

    run_dir = out / "runs" / row.name
    started = time.perf_counter()
    train_seconds = _train_row(row, out, scale, seed)
    data = read_dataset(dataset_dir(out, row.scenario, row.n_robots))
    test = data.batch("test")
    evaluations = {}
    for which in CHECKPOINTS:
        ref = resolve_checkpoint(str(run_dir / "train"), which)
        policy = load_policy(ref, data.info.physics)
        by_sigma = {}
        for eval_sigma in sorted({row.sigma, FIG4_EVAL_SIGMA}):
            result = evaluate(
                policy,
                test,
                data.info.physics,
                sim=scale.sim,
                sigma=eval_sigma,
                n_episodes=scale.test_episodes,
                seed=seed,
                scenario=row.scenario,
                progress=False,
            )
            by_sigma[f"{eval_sigma:g}"] = result.metrics
            if eval_sigma == row.sigma:
                plot_evaluation(result, run_dir / f"trajectories_{which}.png")
        evaluations[which] = {"checkpoint": ref.describe(), "metrics": by_sigma}
    record = {
        "row": asdict(row),
        "sim": scale.sim,
        "train_seconds": train_seconds,
        "evaluations": evaluations,
        "total_seconds": time.perf_counter() - started,
    }
    (run_dir / "metrics.json").write_text(json.dumps(record, indent=2))
    return record


def run_table1(
    out: Path,
    scale_name: str,
    seed: int = 42,
    workers: int = 2,
    checkpoint: str = "best",
    progress: bool = True,
) -> Path:
    """Run (or resume) every row of Table I and write tables and figures; returns the table path.

    ``checkpoint`` picks which evaluated checkpoint the tables and figures show (both are in each
    row's ``metrics.json``).
    """
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"unknown checkpoint {checkpoint!r}: choose one of {', '.join(CHECKPOINTS)}")
    if scale_name not in SCALES:
        raise ValueError(f"unknown scale {scale_name!r}: choose one of {', '.join(SCALES)}")
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    scale = SCALES[scale_name]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = out / "experiment.json"
    if manifest.exists():
        previous = json.loads(manifest.read_text())
        if previous["scale"] != scale_name:
            raise FileExistsError(
                f"{out} holds a {previous['scale']}-scale experiment; use another --out for the "
                f"{scale_name} scale"
            )
    manifest.write_text(json.dumps({"scale": scale_name, "seed": seed, "sizes": asdict(scale)}, indent=2))

    for scenario, n in tqdm(SCENARIO_ROWS, desc="datasets", disable=not progress):
        ensure_dataset(out, scenario, n, scale, seed)
    pending = [row for row in all_rows() if not (out / "runs" / row.name / "metrics.json").exists()]
    if pending:
        # One thread per process; the workers share the machine's cores.
        os.environ["OMP_NUM_THREADS"] = "1"
        with ProcessPoolExecutor(
            max_workers=workers, mp_context=multiprocessing.get_context("spawn")
        ) as pool:
            futures = [pool.submit(_run_row, row, out, scale, seed) for row in pending]
            for future in tqdm(as_completed(futures), total=len(futures), desc="runs", disable=not progress):
                future.result()
    return write_report(out, scale_name, checkpoint)


def _load_records(out: Path) -> dict[Row, dict[str, Any]]:
    records = {}
    for row in all_rows():
        path = out / "runs" / row.name / "metrics.json"
        if path.exists():
            records[row] = json.loads(path.read_text())
    return records


def _metrics(record: dict[str, Any] | None, checkpoint: str, sigma: float) -> dict[str, float] | None:
    return record["evaluations"][checkpoint]["metrics"][f"{sigma:g}"] if record else None


def write_report(out: Path, scale_name: str, checkpoint: str = "best") -> Path:
    """Write ``table1.md``, ``table1.tex`` and the figures of ``checkpoint`` from the finished rows."""
    from cilm_policy.plots import plot_sigma_comparison, plot_training_curves
    from cilm_policy.training import read_train_log

    records = _load_records(out)
    md = [
        f"Table I at {scale_name} scale: ours (paper), {SCALES[scale_name].sim} rollouts of the "
        f"{checkpoint} checkpoint of each run"
        + (" (lowest full-horizon validation loss)" if checkpoint == "best" else ""),
        "",
        "| task | n | sigma | CL | L | E_pos | F | n_comp | collisions/ep | success |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    tex = [
        r"\begin{tabular}{llllrrrr}",
        r"\toprule",
        r"task & $n$ & $\sigma$ & CL & $\mathcal{L}$ & $\mathcal{E}_{pos}$ & $\mathcal{F}$ & $n_{comp}$ \\",
        r"\midrule",
    ]
    for row in all_rows():
        paper = PAPER_TABLE1[(row.scenario, row.n_robots, row.sigma, row.curriculum)]
        metrics = _metrics(records.get(row), checkpoint, row.sigma)
        cells = []
        for name, reference in zip(METRICS, paper, strict=True):
            ours = f"{metrics[name]:.3f}" if metrics else "–"
            cells.append(f"{ours} ({reference:.3f})")
        extra = (
            [f"{metrics['collisions_per_episode']:.2f}", f"{metrics['success_rate']:.2f}"]
            if metrics
            else ["–", "–"]
        )
        cl = "Yes" if row.curriculum else "No"
        md.append(
            f"| {row.scenario} | {row.n_robots} | {row.sigma:g} | {cl} | " + " | ".join(cells + extra) + " |"
        )
        tex.append(f"{row.scenario} & {row.n_robots} & {row.sigma:g} & {cl} & " + " & ".join(cells) + r" \\")
    tex += [r"\bottomrule", r"\end{tabular}"]
    (out / "table1.md").write_text("\n".join(md) + "\n")
    (out / "table1.tex").write_text("\n".join(tex).replace("–", "--") + "\n")

    figures = out / "figures"
    figures.mkdir(exist_ok=True)
    for scenario, n in SCENARIO_ROWS:
        trajectories = out / "runs" / Row(scenario, n, 0.0, True).name / f"trajectories_{checkpoint}.png"
        if trajectories.exists():
            shutil.copyfile(trajectories, figures / f"fig2_trajectories_{scenario}_n{n}.png")
        curves = {}
        for curriculum in (True, False):
            row = Row(scenario, n, 0.0, curriculum)
            log_dir = out / "runs" / row.name / "train"
            if row in records and log_dir.exists():
                label = "curriculum" if curriculum else "fixed K=5"
                curves[label] = [r for r in read_train_log(log_dir) if "val_L" in r]
        if curves:
            plot_training_curves(curves, figures / f"fig3_curves_{scenario}_n{n}.png")
        by_sigma = {
            row.sigma: _metrics(records[row], checkpoint, FIG4_EVAL_SIGMA)
            for row in all_rows()
            if row.scenario == scenario and row.n_robots == n and row.curriculum and row in records
        }
        if by_sigma:
            plot_sigma_comparison(by_sigma, figures / f"fig4_sigma_{scenario}_n{n}.png")
    timing = {row.name: round(rec["total_seconds"], 1) for row, rec in records.items()}
    (out / "timing.json").write_text(json.dumps(timing, indent=2))
    return out / "table1.md"
