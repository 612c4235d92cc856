"""Share LEMURS checkpoints on the Hugging Face Hub: the model card, the exact upload folder, the push.

The upload folder is a checkpoint's ``pretrained_model`` files as lerobot's ``push_model_to_hub``
takes them (``config.json``, ``model.safetensors``, ``train_config.json``, the processor files),
plus ``README.md`` (the card, from ``hub_cards/model_card.md``) and, for every ``cilm-eval``
output folder given, ``eval/<name>/`` with its metrics and plot. It loads again with
``LEMURSPolicy.from_pretrained(folder)`` or, once pushed, ``from_pretrained(repo_id)``.

Cards are rendered with ``ModelCard.from_template`` and never ``validate()``-d: lerobot's own
``generate_model_card`` validates on the Hub and so fails offline.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from huggingface_hub import ModelCard, ModelCardData
from lerobot.configs import PreTrainedConfig

from cilm_data.hub import (
    CARD_NAME,
    CARD_TAGS,
    CITATION_BIBTEX,
    LICENSE,
    PHYSICS_MEANINGS,
    check_hub_access,
    check_repo_id,
    check_separate,
    format_number,
    stage_files,
    template_path,
    upload_folder,
)
from cilm_data.physics import Physics
from cilm_policy.checkpoint import CheckpointRef, resolve_checkpoint
from cilm_policy.configuration_lemurs import LEMURSConfig
from cilm_policy.modeling_lemurs import LEMURSPolicy

MODEL_TEMPLATE = "model_card.md"
# What lerobot's push_model_to_hub uploads from a pretrained_model folder.
POLICY_ALLOW_PATTERNS = ("*.safetensors", "*.json", "*.yaml", "*.md")
POLICY_IGNORE_PATTERNS = ("*.tmp", "*.log", CARD_NAME)
TRAIN_CONFIG_NAME = "train_config.json"
EVAL_DIR = "eval"
# What a cilm-eval --output_dir holds (tools/evaluate.py).
EVAL_TABLE = "metrics.md"
EVAL_FILES = ("metrics.json", "metrics.md", "trajectories.png")
EVAL_PICTURE = "trajectories.png"


@dataclass
class Evaluation:
    """One ``cilm-eval`` output folder to publish with the checkpoint.

    Args:
        name: Its folder name under ``eval/`` in the upload.
        source: The local ``cilm-eval --output_dir``.
    """

    name: str
    source: Path


def resolve_pretrained_dir(checkpoint: Path) -> CheckpointRef:
    """The ``pretrained_model`` folder of a local run, checkpoint or pretrained folder, with its step."""
    ref = resolve_checkpoint(str(Path(checkpoint).expanduser()), "last")
    if ref.which == "hub":
        raise FileNotFoundError(
            f"no checkpoint folder at {checkpoint}: pass a local training run, checkpoint or "
            "pretrained_model folder (a Hub id is already shared)"
        )
    path = Path(ref.path)
    for name in ("config.json", "model.safetensors"):
        if not (path / name).exists():
            raise FileNotFoundError(f"checkpoint {path} has no {name}: save it again with save_pretrained")
    config = json.loads((path / "config.json").read_text())
    if config.get("type") != LEMURSPolicy.name:
        raise ValueError(
            f"{path} is a {config.get('type')!r} policy; cilm-push shares LEMURS checkpoints (type "
            f"{LEMURSPolicy.name!r}): push other lerobot policies with lerobot's own push_model_to_hub"
        )
    return ref


def find_evaluations(eval_dirs: Sequence[Path]) -> list[Evaluation]:
    """Check the ``cilm-eval --output_dir`` folders to publish: each holds a ``metrics.md``; names differ."""
    evaluations = []
    for folder in eval_dirs:
        folder = Path(folder).expanduser().absolute()
        if not (folder / EVAL_TABLE).exists():
            raise FileNotFoundError(
                f"--eval {folder} holds no {EVAL_TABLE}: pass a folder written by cilm-eval --output_dir"
            )
        evaluations.append(Evaluation(folder.name, folder))
    names = [e.name for e in evaluations]
    duplicates = sorted({name for name in names if names.count(name) > 1})
    if duplicates:
        raise ValueError(f"several --eval folders are named {', '.join(duplicates)}: rename them apart")
    return evaluations


def _value(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool | int | float):
        return format_number(value)
    if isinstance(value, str):
        return value
    return f"`{json.dumps(value)}`"


def _describe_checkpoint(ref: CheckpointRef) -> str:
    step = f"step {ref.step}" if ref.step is not None else "step not recorded"
    return step if ref.which == "step" else f"{ref.which} of the run, {step}"


def _schedule(config: LEMURSConfig) -> str:
    if config.curriculum == "baby_steps":
        return (
            f"baby steps, K_e = min({config.k_max}, {config.k_start} + {config.c_k} floor(step / "
            f"{config.c_n})) (the paper's Training Scheduler)"
        )
    if config.curriculum == "fixed":
        return f"fixed horizon K = {config.fixed_horizon} (no curriculum, the paper's baseline)"
    return (
        f"adaptive, K_e from {config.k_start} up to {config.k_max} in steps of {config.c_k} when the "
        f"validation loss has not improved by {format_number(config.adaptive_min_improvement * 100)} % for "
        f"{config.adaptive_patience} validations"
    )


def model_card(
    ref: CheckpointRef,
    repo_id: str,
    dataset_repo_id: str | None = None,
    evaluations: Sequence[Evaluation] = (),
) -> ModelCard:
    """Render the model card of the LEMURS checkpoint ``ref``, offline.

    Args:
        ref: From :func:`resolve_pretrained_dir`.
        repo_id: The Hub id it is shared under.
        dataset_repo_id: Hub id of the training data; by default ``dataset.repo_id`` of
            ``train_config.json``.
        evaluations: ``cilm-eval`` results to show, from :func:`find_evaluations`.
    """
    from lerobot import __version__ as lerobot_version

    path = Path(ref.path)
    try:
        policy = LEMURSPolicy.from_pretrained(path, strict=True)
    except RuntimeError as err:
        detail = " ".join(line.strip() for line in str(err).splitlines()[:2])[:300]
        raise ValueError(
            f"checkpoint {path} does not load with this cilm's LEMURSPolicy ({detail}): push it with the "
            "cilm version that trained it, or retrain"
        ) from None
    config = policy.config
    train_config_file = path / TRAIN_CONFIG_NAME
    train_config = json.loads(train_config_file.read_text()) if train_config_file.exists() else {}
    dataset_repo_id = dataset_repo_id or train_config.get("dataset", {}).get("repo_id") or "not recorded"
    on_hub = dataset_repo_id.count("/") == 1 and not dataset_repo_id.startswith("local/")
    base_fields = {f.name for f in fields(PreTrainedConfig)}
    own_fields = [f.name for f in fields(config) if f.name not in base_fields]
    training_rows = [
        {"name": "checkpoint", "value": _describe_checkpoint(ref)},
        *(
            {"name": name.replace("_", " "), "value": _value(train_config[name])}
            for name in ("steps", "batch_size", "seed")
            if name in train_config
        ),
        {"name": "optimizer", "value": f"Adam, lr {format_number(config.optimizer_lr)}"},
        {"name": "LeRobot version", "value": lerobot_version},
    ]
    card_data = ModelCardData(
        license=LICENSE,
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=[*CARD_TAGS, config.type],
        model_name=config.type,
        datasets=[dataset_repo_id] if on_hub else None,
    )
    context = {
        "repo_id": repo_id,
        "model_title": f"LEMURS policy {repo_id.split('/')[-1]}",
        "policy_type": config.type,
        "n_robots": config.n_robots,
        "comm_radius_m": format_number(config.comm_radius_m),
        "geometry_dim": config.geometry_dim,
        "dataset_repo_id": dataset_repo_id,
        "dataset_url": f"https://huggingface.co/datasets/{dataset_repo_id}" if on_hub else None,
        "training_rows": training_rows,
        "schedule": _schedule(config),
        "current_horizon": policy.current_horizon,
        "curriculum_step": int(policy.curriculum_step),
        "sigma": format_number(config.obs_noise_sigma),
        "config_rows": [
            {"name": name, "value": _value(getattr(config, name))}
            for name in own_fields
            if name not in ("physics", "normalization_mapping")
        ],
        "physics_rows": [
            {
                "name": f.name,
                "value": format_number(getattr(policy.physics, f.name)),
                "meaning": PHYSICS_MEANINGS[f.name],
            }
            for f in fields(Physics)
        ],
        "feature_rows": [
            {"name": name, "type": feature.type.value, "shape": str(tuple(feature.shape))}
            for name, feature in {**config.input_features, **config.output_features}.items()
        ],
        "input_keys": json.dumps(list(config.input_features)),
        "evaluations": [
            {
                "name": e.name,
                "path": f"{EVAL_DIR}/{e.name}",
                "table": (e.source / EVAL_TABLE).read_text().strip(),
                "picture": f"{EVAL_DIR}/{e.name}/{EVAL_PICTURE}"
                if (e.source / EVAL_PICTURE).exists()
                else None,
            }
            for e in evaluations
        ],
        "citation_bibtex": CITATION_BIBTEX,
    }
    return ModelCard.from_template(card_data, template_path=str(template_path(MODEL_TEMPLATE)), **context)


def stage_policy(
    ref: CheckpointRef,
    repo_id: str,
    target: Path,
    dataset_repo_id: str | None = None,
    evaluations: Sequence[Evaluation] = (),
    link: bool = False,
) -> list[str]:
    """Write into the empty folder ``target`` exactly what a push of ``ref`` uploads.

    Returns:
        The staged paths relative to ``target``, sorted.
    """
    files = stage_files(
        Path(ref.path),
        target,
        ignore_patterns=POLICY_IGNORE_PATTERNS,
        allow_patterns=POLICY_ALLOW_PATTERNS,
        link=link,
    )
    for evaluation in evaluations:
        folder = target / EVAL_DIR / evaluation.name
        folder.mkdir(parents=True)
        staged = stage_files(evaluation.source, folder, allow_patterns=EVAL_FILES, link=link)
        files += [f"{EVAL_DIR}/{evaluation.name}/{name}" for name in staged]
    model_card(ref, repo_id, dataset_repo_id, evaluations).save(target / CARD_NAME)
    return sorted([*files, CARD_NAME])


def dry_run_policy(
    checkpoint: Path,
    repo_id: str,
    out: Path,
    overwrite: bool = False,
    dataset_repo_id: str | None = None,
    eval_dirs: Sequence[Path] = (),
) -> Path:
    """Write the folder that ``cilm-push policy`` would upload to the new folder ``out``; no network.

    ``out`` loads with ``LEMURSPolicy.from_pretrained(out)`` and its ``README.md`` with
    ``ModelCard.load``.

    Args:
        checkpoint: A training run folder (its last checkpoint), a checkpoint or a
            ``pretrained_model`` folder.
        repo_id: The Hub id, ``user/name``.
        out: Must not exist unless ``overwrite``.
        overwrite: Replace an existing ``out`` once the new folder is complete.
        dataset_repo_id: Hub id of the training data (default: from ``train_config.json``).
        eval_dirs: ``cilm-eval --output_dir`` folders whose metrics go on the card.
    """
    from cilm_data.lerobot_io import atomic_output_dir

    check_repo_id(repo_id)
    ref = resolve_pretrained_dir(checkpoint)
    evaluations = find_evaluations(eval_dirs)
    check_separate(Path(ref.path), out, "checkpoint")
    for evaluation in evaluations:
        check_separate(evaluation.source, out, "evaluation folder")
    with atomic_output_dir(out, overwrite) as tmp:
        tmp.mkdir(parents=True)
        stage_policy(ref, repo_id, tmp, dataset_repo_id, evaluations)
    return Path(out).expanduser().absolute()


def push_policy(
    checkpoint: Path,
    repo_id: str,
    private: bool | None = None,
    dataset_repo_id: str | None = None,
    eval_dirs: Sequence[Path] = (),
) -> str:
    """Upload a LEMURS checkpoint to the Hub as the model repository ``repo_id``, with its card.

    Nothing local is written. Raises ``cilm_data.hub.HubError`` (offline, not logged in,
    network, refused) before or instead of a partial push. Arguments as :func:`dry_run_policy`.

    Returns:
        The model repository URL.
    """
    check_repo_id(repo_id)
    ref = resolve_pretrained_dir(checkpoint)
    evaluations = find_evaluations(eval_dirs)
    api = check_hub_access()
    with tempfile.TemporaryDirectory(prefix="cilm-push-") as tmp:
        stage_policy(ref, repo_id, Path(tmp), dataset_repo_id, evaluations, link=True)
        return upload_folder(Path(tmp), repo_id, "model", private, api)
