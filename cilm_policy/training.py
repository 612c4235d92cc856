"""Train a LEMURS policy on a cilm dataset: the whole loop, top to bottom, in :func:`train`.

Windows come from the in-memory :class:`~cilm_data.sampling.WindowSampler` at the policy's current
curriculum horizon, so no per-item DataLoader runs. Checkpoints use lerobot's layout and helpers
(``checkpoints/NNNNNN/pretrained_model`` + ``training_state``, ``checkpoints/last``), so they load
with ``LEMURSPolicy.from_pretrained`` and lerobot's tools. The run is driven by ``accelerate`` like
``lerobot-train``: one process on CPU, or several under ``accelerate launch``.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import draccus
import torch
from lerobot.configs.default import WandBConfig
from lerobot.configs.policies import PreTrainedConfig
from lerobot.utils.hub import HubMixin
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from cilm_data.lerobot_io import CilmDataset, read_dataset
from cilm_data.sampling import WindowSampler
from cilm_data.schema import OBS_ENV, OBS_GOAL, OBS_STATE
from cilm_policy.configuration_lemurs import LEMURSConfig
from cilm_policy.metrics import trajectory_metrics
from cilm_policy.modeling_lemurs import LEMURSPolicy

TRAIN_CONFIG_NAME = "train_config.json"
TRAIN_LOG_NAME = "train_log.jsonl"
SAMPLER_STATE_NAME = "cilm_sampler_rng.safetensors"
BEST_CHECKPOINT = "best"


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or Inf; the last good checkpoint is kept."""


@dataclass
class DatasetArgs:
    """Which dataset to train on.

    Args:
        repo_id: The id lerobot records; any ``user/name`` for a local dataset.
        root: The dataset folder (as written by ``cilm-generate`` or ``cilm-video2dataset``).
        split: Episodes to train on.
        val_split: Episodes for the full-horizon validation loss.
    """

    repo_id: str = "local/cilm"
    root: str | None = None
    split: str = "train"
    val_split: str = "val"


@dataclass
class TrainConfig(HubMixin):
    """``cilm-train`` flags, shaped like ``lerobot-train``'s.

    Args:
        dataset: The dataset (``--dataset.root``, ``--dataset.repo_id``).
        policy: The policy config (``--policy.type=lemurs``, ``--policy.*``).
        output_dir: Run folder; must not exist unless ``resume`` or ``overwrite``.
        steps: Total optimizer steps (the paper's E = 5000).
        batch_size: Windows per step (the paper's 100).
        seed: Seeds the weights, the window sampler and the observation noise.
        resume: Continue the run in ``output_dir`` from ``checkpoints/last``.
        overwrite: Replace an existing ``output_dir`` with a new run.
        log_freq: Steps between log lines (JSONL, tqdm, wandb).
        save_freq: Steps between checkpoints; the last step is always saved.
        eval_freq: Steps between full-horizon validation losses (0 disables them).
        val_episodes: Validation episodes (the first of the split, a fixed set) for that loss.
        wandb: Weights & Biases logging, off by default.
    """

    dataset: DatasetArgs = field(default_factory=DatasetArgs)
    policy: PreTrainedConfig | None = None
    output_dir: Path | None = None
    steps: int = 5000
    batch_size: int = 100
    seed: int = 42
    resume: bool = False
    overwrite: bool = False
    log_freq: int = 50
    save_freq: int = 1000
    eval_freq: int = 50
    val_episodes: int = 50
    wandb: WandBConfig = field(default_factory=WandBConfig)

    def validate(self) -> None:
        if self.dataset.root is None:
            raise ValueError("no dataset given: pass --dataset.root=DIR (a folder made by cilm-generate)")
        if self.policy is None:
            self.policy = LEMURSConfig()
        if not isinstance(self.policy, LEMURSConfig):
            raise ValueError(f"cilm-train trains LEMURS policies; got --policy.type={self.policy.type}")
        for name in ("steps", "batch_size", "log_freq", "save_freq", "val_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if self.eval_freq < 0:
            raise ValueError(f"--eval_freq must be >= 0 (0 disables validation), got {self.eval_freq}")
        if self.output_dir is None:
            now = dt.datetime.now()
            self.output_dir = (
                Path("outputs/train") / now.strftime("%Y-%m-%d") / now.strftime("%H-%M-%S_lemurs")
            )
        self.output_dir = Path(self.output_dir)

    @property
    def peft(self) -> None:
        """Asked by lerobot's checkpoint writer; cilm trains whole models, never PEFT adapters."""
        return None

    def _save_pretrained(self, save_directory: Path) -> None:
        with open(Path(save_directory) / TRAIN_CONFIG_NAME, "w") as f, draccus.config_type("json"):
            draccus.dump(self, f, indent=4)


def last_checkpoint(output_dir: Path) -> Path:
    return Path(output_dir) / "checkpoints" / "last"


def parse_config(argv: list[str]) -> TrainConfig:
    """Parse ``cilm-train`` flags; with ``--resume=true`` the run's saved config is the base."""
    from lerobot.configs.parser import parse_arg

    config_path = None
    if parse_arg("resume", argv) in ("true", "True", "1"):
        output_dir = parse_arg("output_dir", argv)
        if output_dir is None:
            raise ValueError("--resume=true needs --output_dir=RUN, the folder of the run to continue")
        config_path = last_checkpoint(Path(output_dir)) / "pretrained_model" / TRAIN_CONFIG_NAME
        if not config_path.exists():
            raise FileNotFoundError(
                f"nothing to resume: {config_path} does not exist; start without --resume"
            )
    return draccus.parse(config_class=TrainConfig, config_path=config_path, args=argv)


def prepare_output_dir(cfg: TrainConfig) -> None:
    out = cfg.output_dir
    if cfg.resume:
        return
    if out.exists():
        if not cfg.overwrite:
            raise FileExistsError(
                f"output folder {out} already exists; pass --resume=true to continue it or --overwrite=true "
                "to replace it"
            )
        shutil.rmtree(out)
    out.mkdir(parents=True)


def _window_batch(
    states: torch.Tensor, goals: torch.Tensor, geometry: torch.Tensor
) -> dict[str, torch.Tensor]:
    batch = {OBS_STATE: states, OBS_GOAL: goals}
    if geometry.shape[-1]:
        batch[OBS_ENV] = geometry
    return batch


@torch.no_grad()
def validate_full_horizon(policy: LEMURSPolicy, data: CilmDataset, cfg: TrainConfig) -> dict[str, float]:
    """Roll the policy out from frame 0 over whole validation episodes, at the trained sigma.

    Returns the full-horizon loss ``val_L`` and ``val_E_pos``, ``val_F`` (the paper's metrics).

    The noise generator is re-seeded every call so that successive validations differ only by the
    weights (the paper's code re-drew its validation windows each time).
    """
    episodes = data.batch(cfg.dataset.val_split)
    episodes = episodes.select(list(range(min(cfg.val_episodes, len(episodes)))))
    device = next(policy.parameters()).device
    episodes = episodes.to(device)
    generator = torch.Generator(device=device).manual_seed(cfg.seed + 1)
    steps = int(episodes.lengths.min()) - 1
    expert = episodes.states[:, : steps + 1]
    predicted = policy.rollout(expert[:, 0], episodes.goals, episodes.geometry, steps, None, generator)
    metrics = trajectory_metrics(
        predicted.cpu(), expert.cpu(), episodes.goals.cpu(), robot_radius_m=data.info.physics.robot_radius_m
    )
    return {"val_L": metrics["L"], "val_E_pos": metrics["E_pos"], "val_F": metrics["F"]}


def _save(
    cfg: TrainConfig,
    step: int,
    policy: LEMURSPolicy,
    optimizer: torch.optim.Optimizer,
    sampler: WindowSampler,
    preprocessor: Any,
    postprocessor: Any,
) -> Path:
    from lerobot.common.train_utils import get_step_checkpoint_dir, save_checkpoint, update_last_checkpoint

    final_dir = get_step_checkpoint_dir(cfg.output_dir, cfg.steps, step)
    # Written under a temporary name so that an interrupted save never replaces the last good one.
    partial_dir = final_dir.with_name(final_dir.name + ".partial")
    shutil.rmtree(partial_dir, ignore_errors=True)
    save_checkpoint(partial_dir, step, cfg, policy, optimizer, None, preprocessor, postprocessor)
    save_file({"state": sampler.generator.get_state()}, partial_dir / "training_state" / SAMPLER_STATE_NAME)
    shutil.rmtree(final_dir, ignore_errors=True)
    partial_dir.rename(final_dir)
    update_last_checkpoint(final_dir)
    return final_dir


def _log(cfg: TrainConfig, record: dict[str, Any], wandb_run: Any) -> None:
    with open(cfg.output_dir / TRAIN_LOG_NAME, "a") as f:
        f.write(json.dumps(record) + "\n")
    if wandb_run is not None:
        wandb_run.log(record, step=record["step"])


def train(cfg: TrainConfig) -> Path:
    """Train and return the last checkpoint's ``pretrained_model`` folder."""
    from accelerate import Accelerator
    from lerobot.common.train_utils import load_training_state
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from cilm_policy.processor_lemurs import make_lemurs_pre_post_processors

    cfg.validate()
    torch.set_flush_denormal(True)
    accelerator = Accelerator(cpu=cfg.policy.device == "cpu")
    if accelerator.is_main_process:
        prepare_output_dir(cfg)
    accelerator.wait_for_everyone()

    # Data: every training episode in one tensor; windows are drawn by indexing.
    data = read_dataset(Path(cfg.dataset.root), cfg.dataset.repo_id)
    train_episodes = data.batch(cfg.dataset.split).to(accelerator.device)
    if cfg.eval_freq:
        data.split_indices(cfg.dataset.val_split)
    sampler = WindowSampler(
        train_episodes,
        torch.Generator(device=accelerator.device).manual_seed(cfg.seed + accelerator.process_index),
    )

    # Policy, optimizer, and on resume their saved state.
    torch.manual_seed(cfg.seed)
    start_step = 0
    meta = LeRobotDatasetMetadata(cfg.dataset.repo_id, root=cfg.dataset.root)
    if cfg.resume:
        checkpoint = last_checkpoint(cfg.output_dir).resolve()
        cfg.policy.pretrained_path = checkpoint / "pretrained_model"
    policy: LEMURSPolicy = make_policy(cfg.policy, ds_meta=meta)
    preprocessor, postprocessor = make_lemurs_pre_post_processors(policy.config)
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    grad_clip_norm = policy.config.get_optimizer_preset().grad_clip_norm
    if cfg.resume:
        start_step, optimizer, _ = load_training_state(checkpoint, optimizer, None)
        sampler.generator.set_state(load_file(checkpoint / "training_state" / SAMPLER_STATE_NAME)["state"])
    policy.train()
    policy, optimizer = accelerator.prepare(policy, optimizer)
    model: LEMURSPolicy = accelerator.unwrap_model(policy)

    wandb_run = None
    if cfg.wandb.enable and accelerator.is_main_process:
        import wandb

        wandb_run = wandb.init(project=cfg.wandb.project, config=draccus.encode(cfg), dir=str(cfg.output_dir))

    best_file = cfg.output_dir / "checkpoints" / BEST_CHECKPOINT / "val.json"
    best_val = json.loads(best_file.read_text())["val_L"] if cfg.resume and best_file.exists() else math.inf
    progress = tqdm(
        range(start_step + 1, cfg.steps + 1),
        initial=start_step,
        total=cfg.steps,
        desc="training",
        disable=not accelerator.is_main_process,
    )
    started = time.perf_counter()
    for step in progress:
        window = sampler.sample(cfg.batch_size, model.current_horizon)
        loss, metrics = policy(_window_batch(window.states, window.goals, window.geometry))
        if not torch.isfinite(loss):
            raise NonFiniteLossError(
                f"loss became {loss.item()} at step {step} (horizon {model.current_horizon}); the last good "
                f"checkpoint is kept in {last_checkpoint(cfg.output_dir)}. Lower --policy.optimizer_lr or "
                "--policy.k_max, or check the dataset for outliers"
            )
        optimizer.zero_grad(set_to_none=True)
        accelerator.backward(loss)
        grad_norm = accelerator.clip_grad_norm_(model.parameters(), grad_clip_norm)
        optimizer.step()
        model.update()

        if accelerator.is_main_process and (step % cfg.log_freq == 0 or step == cfg.steps):
            record = {
                "step": step,
                "loss": loss.item(),
                "grad_norm": float(grad_norm),
                "steps_per_s": (step - start_step) / (time.perf_counter() - started),
                **metrics,
            }
            progress.set_postfix(loss=f"{record['loss']:.4f}", K_e=metrics.get("horizon"))
            _log(cfg, record, wandb_run)
        if cfg.eval_freq and (step % cfg.eval_freq == 0 or step == cfg.steps) and accelerator.is_main_process:
            model.eval()
            val = validate_full_horizon(model, data, cfg)
            model.train()
            model.observe_validation_loss(val["val_L"])
            _log(cfg, {"step": step, "horizon": model.current_horizon, **val}, wandb_run)
            if val["val_L"] < best_val:
                best_val = val["val_L"]
                shutil.rmtree(best_file.parent, ignore_errors=True)
                model.save_pretrained(best_file.parent / "pretrained_model")
                best_file.write_text(json.dumps({"step": step, **val}))
        if accelerator.is_main_process and (step % cfg.save_freq == 0 or step == cfg.steps):
            _save(cfg, step, model, optimizer, sampler, preprocessor, postprocessor)
        accelerator.wait_for_everyone()

    if wandb_run is not None:
        wandb_run.finish()
    return last_checkpoint(cfg.output_dir) / "pretrained_model"


def read_train_log(output_dir: Path) -> list[dict[str, Any]]:
    """The JSONL records of a run, in order."""
    path = Path(output_dir) / TRAIN_LOG_NAME
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
