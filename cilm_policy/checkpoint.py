"""Find and load the LEMURS checkpoint a user names: a run folder, a checkpoint folder or a Hub id."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from cilm_data.physics import Physics
from cilm_policy.modeling_lemurs import LEMURSPolicy

PRETRAINED_DIR = "pretrained_model"


@dataclass
class CheckpointRef:
    """Which checkpoint is evaluated, stated in every result.

    Args:
        path: The ``pretrained_model`` folder, or the Hub id as given.
        which: ``"last"``, ``"best"`` (lowest full-horizon validation loss), ``"step"`` or ``"hub"``.
        step: The training step of the checkpoint, when known.
    """

    path: str
    which: str
    step: int | None

    def describe(self) -> str:
        step = f" at step {self.step}" if self.step is not None else ""
        return f"{self.which} checkpoint{step} ({self.path})"


def _step_of(checkpoint_dir: Path) -> int | None:
    for candidate in (checkpoint_dir / "training_state" / "training_step.json", checkpoint_dir / "val.json"):
        if candidate.exists():
            return int(json.loads(candidate.read_text())["step"])
    return None


def resolve_checkpoint(path_or_id: str, which: str = "last") -> CheckpointRef:
    """Resolve ``path_or_id`` to a ``pretrained_model`` folder or a Hub id.

    Args:
        path_or_id: A training run folder (uses ``checkpoints/<which>``), a checkpoint folder
            (``checkpoints/NNNNNN``), a ``pretrained_model`` folder, or a Hub repo id.
        which: For a run folder, ``"last"`` or ``"best"``.
    """
    if which not in ("last", "best"):
        raise ValueError(f"unknown checkpoint choice {which!r}: choose last or best")
    path = Path(path_or_id).expanduser()
    if not path.exists():
        if path_or_id.count("/") == 1 and not path_or_id.startswith((".", "/", "~")):
            return CheckpointRef(path=path_or_id, which="hub", step=None)
        raise FileNotFoundError(
            f"no checkpoint at {path}: pass a training run folder, a checkpoint or a Hub id"
        )
    if (path / "checkpoints").is_dir():
        checkpoint_dir = path / "checkpoints" / which
        if not checkpoint_dir.exists():
            raise FileNotFoundError(f"run {path} has no {which} checkpoint ({checkpoint_dir} is missing)")
        checkpoint_dir = checkpoint_dir.resolve()
        return CheckpointRef(str(checkpoint_dir / PRETRAINED_DIR), which, _step_of(checkpoint_dir))
    if (path / PRETRAINED_DIR).is_dir():
        return CheckpointRef(str((path / PRETRAINED_DIR).resolve()), "step", _step_of(path))
    if (path / "config.json").exists():
        return CheckpointRef(str(path.resolve()), "step", _step_of(path.resolve().parent))
    raise FileNotFoundError(f"{path} holds no LEMURS checkpoint (no config.json or checkpoints/ inside)")


def load_policy(ref: CheckpointRef, dataset_physics: Physics | None = None) -> LEMURSPolicy:
    """Load the policy of ``ref``; refuse physics that differ from the dataset's.

    A LEMURS policy runs on any team size, but it was trained through one robot model: evaluating
    it on data of another model would measure the mismatch, not the policy.
    """
    policy = LEMURSPolicy.from_pretrained(ref.path)
    if dataset_physics is not None and policy.config.physics is not None:
        trained = Physics.from_dict(policy.config.physics)
        differ = trained.mismatch(dataset_physics)
        if differ:
            details = ", ".join(
                f"{name} {getattr(trained, name)} vs {getattr(dataset_physics, name)}" for name in differ
            )
            raise ValueError(
                f"the checkpoint was trained with other physics than the dataset ({details}); evaluate on a "
                "dataset made with the same physics, or retrain on this one"
            )
    return policy
