"""Save a learned model (and the seen set of its novelty reward) to one file and load it back.

The paper's point is that a model learned without reward is used later for a task; a checkpoint
carries the model across processes: `python -m vanir_torch.train --task-from <model.pt>` plans a
task on it. A checkpoint is a torch file of plain tensors and a format tag, loaded with
`weights_only=True` (no code runs on load). A truncated, corrupt or foreign file raises
`CheckpointError` naming the file.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from vanir_torch.config import from_dict, to_dict
from vanir_torch.model.factored import FactoredForestModel, FactoredModelConfig
from vanir_torch.simulator import SeenStateActions

FORMAT = "vanir-torch-model"
VERSION = 1


class CheckpointError(ValueError):
    """A file that is not a loadable vanir-torch model checkpoint."""


def save_model(path: str | Path, model: FactoredForestModel, seen: SeenStateActions | None = None) -> Path:
    """Write the model (and the seen set) to `path` atomically (a temporary file, then a rename)."""
    if not isinstance(model, FactoredForestModel) or not hasattr(model.forest, "state_dict"):
        raise CheckpointError(
            f"checkpoints hold factored models with hard trees, got {type(model).__name__}"
            f" with {type(getattr(model, 'forest', None)).__name__}"
        )
    path = Path(path)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": to_dict(model.config),
        "shape": torch.tensor([model.num_trials, model.num_features, model.num_actions]),
        "feature_low": model.feature_low.cpu(),
        "feature_high": model.feature_high.cpu(),
        "model": {name: tensor.cpu() for name, tensor in model.state_dict().items()},
    }
    if seen is not None:
        payload["seen"] = {"states": seen.states[:, : seen.count].cpu(), "actions": seen.actions[:, : seen.count].cpu()}
    partial = path.with_name(path.name + ".partial")
    torch.save(payload, partial)
    os.replace(partial, path)
    return path


def load_model(path: str | Path, device: torch.device | str = "cpu") -> tuple[FactoredForestModel, SeenStateActions | None]:
    """Read a checkpoint written by `save_model`; any problem is a CheckpointError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"model checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except Exception as error:  # torch raises many kinds for truncated or foreign files
        raise CheckpointError(f"{path} is not a readable vanir-torch checkpoint ({type(error).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a vanir-torch model checkpoint (no {FORMAT!r} format tag)")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path} has checkpoint version {payload.get('version')}, this code reads {VERSION}")
    try:
        trials, features, actions = payload["shape"].tolist()
        config = from_dict(FactoredModelConfig, payload["config"])
        model = FactoredForestModel(
            config, trials, features, actions, payload["feature_low"], payload["feature_high"],
            seeds=payload["model"]["seeds"], device=device,
        )
        model.load_state_dict(payload["model"])
        seen = None
        if "seen" in payload:
            count = payload["seen"]["states"].shape[1]
            seen = SeenStateActions(trials, features, max(count, 1), device)
            seen.states[:, :count], seen.actions[:, :count] = payload["seen"]["states"], payload["seen"]["actions"]
            seen.count = count
    except (KeyError, ValueError, TypeError, RuntimeError, AttributeError) as error:
        raise CheckpointError(f"{path} is a damaged vanir-torch checkpoint: {error}") from None
    return model, seen
