"""Save a learned model (and the seen set of its novelty reward) to one file and load it back.

The paper's point is that a model learned without reward is used later for a task; a checkpoint
carries the model across processes: `python -m vanir_torch.train --task-from <model.pt>` plans a
task on it. A checkpoint is a torch file of plain tensors, strings and a format tag, loaded with
`weights_only=True` (no code runs on load). It names the model class ("FactoredForestModel" with
"hard" or "soft" trees, or "TabularModel") and holds what rebuilds it: the sizes, the configs
and the model's `state_dict`. A truncated, corrupt or foreign file raises `CheckpointError`
naming the file.

`model_payload` / `model_from_payload` are the same checkpoint as an in-memory dict (what a worker
process or Ray task hands back to the driver, see `vanir_torch.runner`).

An agent's results folder holds its model as `model.pt`, or, for a run of several trial batches,
one checkpoint per batch (`model-batch0.pt`, `model-batch1.pt`, ...: `model_file_name`);
`checkpoint_files` finds them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from vanir_torch.config import ConfigError, from_dict, to_dict
from vanir_torch.environment import EnvSpec
from vanir_torch.files import write_atomically
from vanir_torch.model.factored import MAX_EXPERIENCES, FactoredForestModel, FactoredModelConfig
from vanir_torch.model.hard import HardForest
from vanir_torch.model.soft import SoftForest, SoftForestConfig
from vanir_torch.model.tabular import TabularModel
from vanir_torch.seen import SeenStateActions

FORMAT = "vanir-torch-model"
# 1: factored models with hard trees only; 2: seen sets without per-trial counts; 3: num_trees also in the
# forest configs (always the model's; dropped on reading); 4: soft trees trained from scratch; 5: tabular
# models keyed by their own state-action hash. All still read, except a version <= 4 soft forest (this
# code's soft trees are grown as hard trees) and a version <= 5 tabular model (its stored keys are not
# this code's `state_table` codes, and the states they hashed are not stored): both refused in one line.
VERSION = 6
FOREST_TYPES = {"hard": HardForest, "soft": SoftForest}


class CheckpointError(ValueError):
    """A file that is not a loadable vanir-torch model checkpoint."""


def model_file_name(batch: int, num_batches: int) -> str:
    """The checkpoint file of a trial batch in an agent's results folder."""
    return "model.pt" if num_batches == 1 else f"model-batch{batch}.pt"


def checkpoint_files(path: str | Path) -> list[Path]:
    """The checkpoints `path` names: a file is itself; an agent's results folder gives its model.pt,
    or else its per-batch checkpoints in batch order. CheckpointError when there are none (for a
    missing model.pt beside per-batch checkpoints, the message says to pass the folder)."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        beside = path.name == "model.pt" and any(path.parent.glob("model-batch*.pt"))
        hint = f"; {path.parent} holds per-batch checkpoints: pass the folder to use them all" if beside else ""
        raise CheckpointError(f"model checkpoint {path} does not exist{hint}")
    if (path / "model.pt").is_file():
        return [path / "model.pt"]
    candidates = sorted(path.glob("model-batch*.pt"))
    if not candidates:
        raise CheckpointError(f"{path} holds no model checkpoint (model.pt or model-batch<k>.pt)")
    unnumbered = [file.name for file in candidates if batch_number(file) is None]
    if unnumbered:
        raise CheckpointError(f"{path} holds checkpoints named unlike model-batch<k>.pt: {', '.join(unnumbered)}")
    batches = sorted(candidates, key=batch_number)
    numbers = [batch_number(file) for file in batches]
    if numbers != list(range(len(batches))):
        raise CheckpointError(f"{path} holds the checkpoints of batches {numbers}, not 0 to {len(batches) - 1}")
    return batches


def batch_number(path: str | Path) -> int | None:
    """k of a file named model-batch<k>.pt (None for any other name)."""
    match = re.fullmatch(r"model-batch([0-9]+)\.pt", Path(path).name)
    return int(match.group(1)) if match else None


def model_payload(model, seen: SeenStateActions | None = None) -> dict:
    """The checkpoint of a model (and seen set) as a dict of plain tensors and strings (on the CPU)."""
    model_class = type(model).__name__
    if model_class not in _MODEL_CLASSES:
        raise CheckpointError(f"checkpoints hold {' or '.join(_MODEL_CLASSES)}, got {model_class}")
    payload: dict = {"format": FORMAT, "version": VERSION, "model_class": model_class}
    payload.update(_MODEL_CLASSES[model_class].header(model))
    payload["shape"] = torch.tensor([model.num_trials, model.num_features, model.num_actions])
    payload["model"] = {name: tensor.cpu() for name, tensor in model.state_dict().items()}
    if seen is not None:
        payload["seen"] = {
            "states": seen.states[:, : seen.rows_used].cpu(),
            "actions": seen.actions[:, : seen.rows_used].cpu(),
            "counts": seen.counts().cpu(),
            "capacity": torch.tensor(seen.capacity),
        }
    return payload


def checkpointable_payload(model, seen: SeenStateActions | None = None) -> dict | None:
    """`model_payload`, or None for no model or one checkpoints do not hold (IAC's region tree)."""
    if model is None:
        return None
    try:
        return model_payload(model, seen)
    except CheckpointError:
        return None


def save_model(path: str | Path, model, seen: SeenStateActions | None = None) -> Path:
    """Write the model (and the seen set) to `path` atomically (a temporary file, then a rename)."""
    return save_payload(path, model_payload(model, seen))


def save_payload(path: str | Path, payload: dict) -> Path:
    """Write a `model_payload` to `path` atomically; `load_model` reads it."""
    return write_atomically(path, lambda partial: torch.save(payload, partial))


def load_model(path: str | Path, device: torch.device | str = "cpu",
               spec: EnvSpec | None = None) -> tuple[object, SeenStateActions | None]:
    """Read a checkpoint written by `save_model`; any problem is a CheckpointError naming the file,
    and so is a model of another domain than `spec`'s (if given: the features, their ranges, the
    actions)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"model checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except Exception as error:  # torch raises many kinds for truncated or foreign files
        raise CheckpointError(f"{path} is not a readable vanir-torch checkpoint ({type(error).__name__})") from None
    return model_from_payload(payload, device, source=str(path), spec=spec)


def model_from_payload(payload, device: torch.device | str = "cpu", source: str = "checkpoint",
                       spec: EnvSpec | None = None) -> tuple[object, SeenStateActions | None]:
    """Rebuild the model (and seen set) of a `model_payload`; problems name `source`; with a
    `spec`, a model of another domain is refused before anything is allocated."""
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{source} is not a vanir-torch model checkpoint (no {FORMAT!r} format tag)")
    version = payload.get("version")
    if version not in range(1, VERSION + 1):
        raise CheckpointError(f"{source} has checkpoint version {version}, this code reads 1 to {VERSION}")
    model_class = payload.get("model_class", "FactoredForestModel")
    try:
        trials, features, actions = payload["shape"].tolist()
        # The sizes allocate memory: they must be those of the tensors the file holds.
        held = payload["model"]["targets"].shape[0]
        if held != trials:
            raise ValueError(f"its shape claims {trials} trials, its tensors hold {held}")
        if spec is not None:
            _check_domain(payload, features, actions, spec, source)
        if model_class not in _MODEL_CLASSES:
            raise CheckpointError(f"{source} holds an unknown model class {model_class!r}")
        model = _MODEL_CLASSES[model_class].build(payload, version, source, trials, features, actions, device)
        model.load_state_dict({name: tensor.to(device) for name, tensor in payload["model"].items()})
        seen = None
        if "seen" in payload:
            seen = _seen_set(payload["seen"], trials, features, actions, device)
    except CheckpointError:
        raise
    except (KeyError, ValueError, TypeError, RuntimeError, AttributeError, ConfigError) as error:
        raise CheckpointError(f"{source} is a damaged vanir-torch checkpoint: {error}") from None
    return model, seen


def _check_domain(payload: dict, features: int, actions: int, spec: EnvSpec, source: str) -> None:
    """A model learned on another domain (feature or action count, or, where the checkpoint
    records them, feature ranges: a `texplore_code` Light World model on the `paper` world) would
    plan garbage or fail deep in the planner."""
    if (features, actions) != (spec.num_features, spec.num_actions):
        raise CheckpointError(f"{source} is a model of {features} features and {actions} actions; this world has "
                              f"{spec.num_features} features and {spec.num_actions} actions")
    if "feature_low" in payload:
        low, high = payload["feature_low"].cpu().float(), payload["feature_high"].cpu().float()
        same_low = torch.equal(low, spec.feature_low.cpu().float())
        if not (same_low and torch.equal(high, spec.feature_high.cpu().float())):
            raise CheckpointError(f"{source} is a model of features ranging up to {high.tolist()}, this world's "
                                  f"range up to {spec.feature_high.tolist()}: plan it on the preset it was learned on")


def _seen_set(stored: dict, trials: int, features: int, num_actions: int, device) -> SeenStateActions:
    """The seen set of a payload; versions 1-2 stored every experience (repeats too) without counts."""
    states, actions = stored["states"], stored["actions"]
    rows = states.shape[1]
    if states.shape != (trials, rows, features) or actions.shape != (trials, rows):
        raise ValueError(f"seen states {tuple(states.shape)} and actions {tuple(actions.shape)} do not fit "
                         f"{trials} trials of {features} features")
    counts = stored.get("counts", torch.full((trials,), rows, dtype=torch.int64))
    capacity = int(stored.get("capacity", max(rows, 1)))
    if counts.shape != (trials,) or bool((counts < 0).any()) or bool((counts > rows).any()):
        raise ValueError(f"seen counts must be {trials} values in [0, {rows}], got {counts.tolist()}")
    if capacity < rows:
        raise ValueError(f"seen capacity {capacity} is below its {rows} stored rows")
    seen = SeenStateActions(trials, features, capacity, device, num_actions=num_actions)
    valid = torch.arange(rows)[None, :] < counts[:, None]
    seen.add_many(states.to(device), actions.to(device), valid.to(device))
    return seen


def _without_num_trees(table: dict) -> dict:
    """A forest config of a version <= 3 checkpoint, less the num_trees it then also held."""
    return {name: value for name, value in table.items() if name != "num_trees"}


def _factored_header(model: FactoredForestModel) -> dict:
    forest_type = next((name for name, kind in FOREST_TYPES.items() if type(model.forest) is kind), None)
    if forest_type is None:
        raise CheckpointError(f"checkpoints hold hard or soft forests, got {type(model.forest).__name__}")
    header = {"forest_type": forest_type, "config": to_dict(model.config),
              "feature_low": model.feature_low.cpu(), "feature_high": model.feature_high.cpu()}
    if forest_type == "soft":
        header["forest_config"] = to_dict(model.forest.config)
    return header


def _factored_model(payload: dict, version: int, source: str, trials: int, features: int, actions: int,
                    device) -> FactoredForestModel:
    forest_type = payload.get("forest_type", "hard")
    if forest_type not in FOREST_TYPES:
        raise ValueError(f"unknown forest type {forest_type!r}")
    if forest_type == "soft" and version < 5:
        raise CheckpointError(f"{source} holds soft trees trained from scratch (checkpoint version {version}); "
                              "this code's soft trees are grown as hard trees: refit the model")
    stored = dict(payload["config"])
    if isinstance(stored.get("forest"), dict):
        stored["forest"] = _without_num_trees(stored["forest"])
    config = from_dict(FactoredModelConfig, stored)
    forest = None
    if forest_type == "soft":
        soft = from_dict(SoftForestConfig, payload["forest_config"])
        forest = SoftForest(soft, num_trees=config.num_trees, device=device, growth=config.forest)
    return FactoredForestModel(
        config, trials, features, actions, payload["feature_low"], payload["feature_high"],
        seeds=payload["model"]["seeds"], forest=forest, device=device,
    )


def _tabular_header(model: TabularModel) -> dict:
    return {"max_experiences": torch.tensor(model.max_experiences)}


def _tabular_model(payload: dict, version: int, source: str, trials: int, features: int, actions: int,
                   device) -> TabularModel:
    if version < 6:
        raise CheckpointError(f"{source} holds a tabular model keyed by an older state-action hash (checkpoint "
                              f"version {version}); this code cannot rekey it: refit the model")
    capacity = int(payload["max_experiences"])
    if not 1 <= capacity <= MAX_EXPERIENCES:
        raise ValueError(f"max_experiences must be in [1, 2**20], got {capacity}")
    return TabularModel(trials, features, actions, capacity, device=device)


@dataclass(frozen=True)
class _ModelClass:
    """How a checkpointable model class is written (`header`: what rebuilds it, beside its
    state_dict) and rebuilt (`build`: an empty model of that header, refusing what it cannot read)."""

    header: Callable[[object], dict]
    build: Callable[..., object]


# The model classes checkpoints hold, by the name a payload records.
_MODEL_CLASSES = {
    "FactoredForestModel": _ModelClass(_factored_header, _factored_model),
    "TabularModel": _ModelClass(_tabular_header, _tabular_model),
}
