"""One experiment: every agent of a config, B trials each, through the paper's phases.

An agent's trials run as one batch (`trial_batches = 1`, the default) or as several batches with
their own random streams, so that separate processes can run them at once (`vanir_torch.runner`);
`merge_runs` joins the batches' results along the trial axis.

The env is Light World (the paper's) or any gymnasium env the agents can take (`vanir_torch.domain`
says what each kind of env gives). For each agent (paper section 4):
1. **exploration**: `exploration_steps` steps with no external reward; the model's accuracy every
   `evaluation_interval` steps on a fixed sample (`Domain.probe`); on Light World, every press
   action by the category of the state it was taken in.
2. **task**: the agent's learned model, planned on with UCT for the task reward (1 per room
   transition; another env's own reward, or the one its model learned with `model.reward_model`)
   and no intrinsic reward, for `task_steps` steps; the cumulative reward beside the exact
   optimum. `task_reset` restarts the world from the start distribution (default: yes, so every
   agent faces the same task); `task_keep_learning` lets the model keep learning (default: no,
   the paper tests "using their learned transition models").
3. **combined**: a fresh agent from scratch, intrinsic + external reward, `combined_steps` steps; the
   cumulative external reward. Agents that do not plan act as in exploration.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import torch
from torch import Tensor

from envs import LIGHT_WORLD_ID
from envs.lightworld import NUM_FEATURES, PRESETS, PressCategory
from vanir_torch.agents.base import Agent, ForestType
from vanir_torch.agents.iac import IACAgent, IACConfig
from vanir_torch.agents.least_taken import LeastTakenAgent, LeastTakenConfig
from vanir_torch.agents.random_agent import RandomAgent, RandomAgentConfig
from vanir_torch.agents.texplore_vanir import TexploreVanirAgent, TexploreVanirConfig
from vanir_torch.cell_maps import CellMaps
from vanir_torch.domain import Domain, EnvSource, make_domain
from vanir_torch.environment import EnvSpec
from vanir_torch.evaluation import ExactMarginalModel
from vanir_torch.model.factored import FactoredModelConfig
from vanir_torch.model.random_streams import hash_keys
from vanir_torch.model.soft import SoftForestConfig
from vanir_torch.planner import PlannerConfig
from vanir_torch.progress import progress
from vanir_torch.rewards import LearnedTaskReward, RewardScale, RewardWeights

AgentKind = Literal["texplore_vanir", "random", "least_taken", "tabular", "iac"]
AGENT_KINDS = get_args(AgentKind)
# Bounds checked at load, so that a run cannot fail for memory or a file name after it started.
MAX_AGENT_NAME = 64
# An agent's results are the folder <out>/<name>: these names are the folder's own.
RESERVED_NAMES = {"plots": "plots folder"}
MAX_TRIALS = 10_000
MAX_EVALUATION_SAMPLES = 1_000_000
# The TEXPLORE-VANIR hyperparameters an agent table may set: AgentSpec takes their defaults from
# TexploreVanirConfig, and `texplore_vanir_config` hands them on by name.
TEXPLORE_VANIR_FIELDS = ("variance_weight", "novelty_weight", "external_weight", "reward_scale", "replan_on_change",
                         "prediction_cache")
# The AgentSpec fields only some kinds use, and those kinds; another kind must leave them at
# their defaults, and `--set agents.x=...` sets x of the agents that use it.
KIND_FIELDS = {
    **{name: ("texplore_vanir",) for name in TEXPLORE_VANIR_FIELDS},
    "forest": ("texplore_vanir", "random", "least_taken"),
}


def agent_takes(keys: list[str], agent: dict) -> bool:
    """Whether the override `agents.<field>=...` (keys) reaches this agent table: every agent
    unless the field is one its kind does not use (`KIND_FIELDS`). For `config.apply_overrides`."""
    if keys[0] != "agents" or len(keys) != 2:
        return True
    return agent.get("kind", "texplore_vanir") in KIND_FIELDS.get(keys[1], AGENT_KINDS)


@dataclass(frozen=True)
class AgentSpec:
    """One agent of an experiment (a line of a paper figure)."""

    name: str
    """label in the results and plots, e.g. "vanir_v1_n3"."""
    kind: AgentKind = "texplore_vanir"
    """which agent: TEXPLORE-VANIR or one of the paper's baselines."""
    forest: ForestType = "hard"
    """the trees of the forest model (texplore_vanir, random and least_taken: the agents with one)."""
    # texplore_vanir only (`TEXPLORE_VANIR_FIELDS`): TexploreVanirConfig's fields, documented there.
    variance_weight: float = TexploreVanirConfig.variance_weight
    """v, the coefficient of the variance reward."""
    novelty_weight: float = TexploreVanirConfig.novelty_weight
    """n, the coefficient of the novelty reward."""
    external_weight: float = TexploreVanirConfig.external_weight
    """the planner's weight on the task reward in the task and combined phases."""
    reward_scale: RewardScale = TexploreVanirConfig.reward_scale
    """the intrinsic rewards' scale: the authors' code or the paper's eqs. 3 and 5."""
    replan_on_change: bool = TexploreVanirConfig.replan_on_change
    """clear a trial's UCT values when its model or reward changes (False: the authors' count capping)."""
    prediction_cache: int = TexploreVanirConfig.prediction_cache
    """slots per trial caching the model's answers between model changes (0: off)."""

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").replace("-", "").isalnum():
            raise ValueError(f"agent name must be letters, digits, '_' or '-', got {self.name!r}")
        if self.name in RESERVED_NAMES:
            raise ValueError(f"agent name {self.name!r} is the name of a results folder's own "
                             f"{RESERVED_NAMES[self.name]}; choose another")
        if len(self.name) > MAX_AGENT_NAME:  # it names the agent's results folder and files
            raise ValueError(f"agent name must be at most {MAX_AGENT_NAME} characters, got {len(self.name)}: "
                             f"{self.name[:20]!r}...")
        RewardWeights(self.variance_weight, self.novelty_weight, self.external_weight)
        # A field an agent kind does not use must keep its default: a changed one would be ignored.
        for name, kinds in KIND_FIELDS.items():
            if self.kind not in kinds and getattr(self, name) != AgentSpec.__dataclass_fields__[name].default:
                raise ValueError(f"agent {self.name!r}: {name} applies to {', '.join(kinds)} agents only, "
                                 f"got {getattr(self, name)!r} for kind {self.kind!r}")


def agent_label(spec: AgentSpec) -> str:
    """How figures name an agent, as the paper does: "TEXPLORE-VANIR v=1, n=3", "random", ...;
    a TEXPLORE-VANIR agent without intrinsic rewards is the paper's "only external rewards" agent."""
    if spec.kind == "texplore_vanir" and spec.variance_weight == spec.novelty_weight == 0.0:
        return "TEXPLORE-VANIR, external reward only"
    if spec.kind == "texplore_vanir":
        return f"TEXPLORE-VANIR v={spec.variance_weight:g}, n={spec.novelty_weight:g}"
    return {"random": "random", "least_taken": "least-taken", "tabular": "tabular model", "iac": "IAC"}[spec.kind]


def agent_labels(agents: list[AgentSpec]) -> dict[str, str]:
    """Each agent's `agent_label` by name; two agents that differ only in fields the label does not
    show keep their names beside it."""
    labels = [agent_label(spec) for spec in agents]
    return {spec.name: label if labels.count(label) == 1 else f"{label} ({spec.name})"
            for spec, label in zip(agents, labels, strict=True)}


@dataclass(frozen=True)
class ExperimentConfig:
    """A batch of trials of each agent on an env (Light World: the paper's) through the paper's
    evaluation phases."""

    agents: tuple[AgentSpec, ...] = (AgentSpec(name="vanir_v1_n3"),)
    """the agents to run, each as its own batch of num_trials trials."""
    env: str = LIGHT_WORLD_ID
    """the gymnasium id of the domain: Light World (the paper's), or any registered env with Discrete
    actions and a flat Box or MultiDiscrete observation space (docs/environments.md)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict, hash=False)
    """keyword arguments of gymnasium.make for env (not Light World's: its dynamics are `preset`)."""
    wrapper: str = ""
    """"module:callable" applied to each made env, e.g. a wrapper that factors its observation ("": none)."""
    preset: Literal["paper", "texplore_code"] = "paper"
    """Light World's dynamics: the paper's text or the authors' code."""
    num_trials: int = 30
    """B, independent trials per agent (the paper: 30)."""
    seed: int = 0
    """the seed of everything: same config + seed = same numbers."""
    trial_batches: int = 1
    """split each agent's trials into this many batches, each with its own random streams, to run them
    in parallel (--processes)."""
    exploration_steps: int = 1000
    """steps of the exploration phase with no external reward (the paper: 1000)."""
    evaluation_interval: int = 25
    """steps between model-accuracy evaluations (the paper: 25)."""
    evaluation_samples: int = 5000
    """state-actions in the accuracy sample (the paper: 5000)."""
    cell_map_interval: int = 100
    """exploration steps between the recording's maps of curiosity and model error per cell (0: none)."""
    task_steps: int = 1000
    """steps of the task phase on the learned model (the paper: 1000; 0 skips it)."""
    task_reset: bool = True
    """restart the world from the start distribution before the task phase."""
    task_keep_learning: bool = False
    """let the model keep learning during the task phase."""
    combined_steps: int = 1000
    """steps of the intrinsic + external phase from scratch (the paper: 1000; 0 skips it)."""
    model: FactoredModelConfig = field(default_factory=FactoredModelConfig)
    """the forest model of every agent that learns one."""
    soft_forest: SoftForestConfig = field(default_factory=SoftForestConfig)
    """the soft trees' temperature and pruning, for the agents whose forest is "soft"."""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    """the UCT planner of the exploration phase (and of the others without a task_planner)."""
    task_planner: PlannerConfig | None = None
    """the UCT planner of the task and combined phases (a full table: unset fields take
    PlannerConfig's defaults); None: `planner`."""
    iac: IACConfig = field(default_factory=IACConfig)
    """the IAC baseline's hyperparameters."""
    device: str = "cpu"
    """torch device of every tensor ("cpu", "cuda", ...)."""

    def __post_init__(self) -> None:
        if not self.agents:
            raise ValueError("agents must list at least one agent")
        names = [agent.name for agent in self.agents]
        duplicate = next((name for name in names if names.count(name) > 1), None)
        if duplicate:
            raise ValueError(f"agent names must be unique, {duplicate!r} appears twice")
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {self.preset!r}")
        num_features = check_env(self)
        for name in ("num_trials", "trial_batches", "evaluation_interval", "evaluation_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name, bound in (("num_trials", MAX_TRIALS), ("evaluation_samples", MAX_EVALUATION_SAMPLES)):
            if getattr(self, name) > bound:
                raise ValueError(f"{name} must be <= {bound}, got {getattr(self, name)}")
        if not 0 <= self.seed < 2**63:
            raise ValueError(f"seed must be in [0, 2**63), got {self.seed}")
        check_device(self.device)
        if self.trial_batches > self.num_trials:
            raise ValueError(f"trial_batches={self.trial_batches} is more than num_trials={self.num_trials}")
        for name in ("exploration_steps", "task_steps", "combined_steps", "cell_map_interval"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.model.feature_order and len(self.model.feature_order) != num_features:
            raise ValueError(f"model.feature_order must order the env's {num_features} features, got "
                             f"{len(self.model.feature_order)}")
        for agent in self.agents:  # each TEXPLORE-VANIR agent's own checks, named after it
            if agent.kind == "texplore_vanir":
                try:
                    texplore_vanir_config(agent, self)
                except ValueError as error:
                    raise ValueError(f"agent {agent.name!r}: {error}") from None
        # The experiences each model must hold: the exploring agent's (and its task's, when the
        # model keeps learning), and the combined phase's fresh agent's.
        explored = ("exploration_steps", self.exploration_steps)
        if self.task_keep_learning:
            explored = ("exploration_steps + task_steps", self.exploration_steps + self.task_steps)
        capacities = [("model.max_experiences", self.model.max_experiences)]
        if any(agent.kind == "iac" for agent in self.agents):
            capacities.append(("iac.max_experiences", self.iac.max_experiences))
        for capacity_name, capacity in capacities:
            for name, steps in (explored, ("combined_steps", self.combined_steps)):
                if steps > capacity:
                    raise ValueError(f"{capacity_name}={capacity} is below {name}={steps}")


def check_device(device: str) -> None:
    """Refuse a torch device that this machine's torch cannot use."""
    try:
        kind = torch.device(device).type
    except RuntimeError:
        raise ValueError(f"device {device!r} is not a torch device (e.g. 'cpu', 'cuda', 'cuda:1')") from None
    available = {"cpu": lambda: True, "cuda": torch.cuda.is_available, "mps": torch.backends.mps.is_available}
    if not available.get(kind, lambda: False)():
        raise ValueError(f"device {device!r} is not available on this machine (torch {torch.__version__})")


def env_source(config: ExperimentConfig) -> EnvSource:
    """How to make the config's env."""
    return EnvSource(config.env, tuple(sorted(config.env_kwargs.items())), config.wrapper)


def check_env(config: ExperimentConfig) -> int:
    """Refuse an env the experiment cannot run (unknown id, bad kwargs or wrapper, unsupported
    spaces, phases that need a reward the env has none of); returns its number of features."""
    if config.env == LIGHT_WORLD_ID:
        if config.env_kwargs or config.wrapper:
            raise ValueError("env_kwargs and wrapper do not apply to Light World (its dynamics are set by preset)")
        return NUM_FEATURES
    if config.preset != ExperimentConfig.preset:
        raise ValueError(f"preset applies to Light World only, got preset={config.preset!r} for env {config.env!r}")
    source = env_source(config)
    try:
        spec = source.spec()
        has_reward = source.has_table()
    except ValueError as error:
        raise ValueError(f"env {config.env!r}: {error}") from None
    phases = [name for name in ("task_steps", "combined_steps") if getattr(config, name) > 0]
    if phases and not (has_reward or config.model.reward_model):
        raise ValueError(f"env {config.env!r}: {' and '.join(phases)} need a reward function the planner can use, "
                         "which only Light World and the factored toy-text envs give (envs.toy_text); set "
                         "model.reward_model=true to learn it, or "
                         f"{' and '.join(f'{name}=0' for name in phases)}")
    return spec.num_features


def planned_reward(config: ExperimentConfig, domain: Domain, model) -> tuple[object, float]:
    """The reward the task and combined phases plan for, and its range (the planner's bonus
    scale): the one `model` learns where it learns one (`model.reward_model`), else the env's
    own (`Domain.task_reward`), else 0 (a baseline without a reward model on an env without a
    reward function). The range is the domain's in every case (1 where the env gives none: a
    learned reward's range is not known in advance, and one measured per batch would tie a
    trial's plan to its batch's other trials); scale `task_planner.exploration_constant` for
    rewards far from [0, 1]."""
    if config.model.reward_model and model.learns_reward:
        return LearnedTaskReward(model), domain.task_reward_range
    if domain.task_reward is not None:
        return domain.task_reward, domain.task_reward_range
    return LearnedTaskReward(model), domain.task_reward_range


def experiment_domain(config: ExperimentConfig) -> Domain:
    """The config's env as the experiment uses it (the same for the same config)."""
    return make_domain(env_source(config), config.preset, config.evaluation_samples, config.seed, config.device)


@dataclass
class AgentRun:
    """Everything one agent's batch of trials produced; tensors are [steps, B] unless noted."""

    name: str
    accuracy_steps: list[int] = field(default_factory=list)
    accuracy_joint: list[Tensor] = field(default_factory=list)  # each [B]
    accuracy_per_feature: list[Tensor] = field(default_factory=list)  # each [B]
    states: Tensor | None = None  # [T + 1, B, F] the exploration trajectory
    actions: Tensor | None = None  # [T, B]
    press_category: Tensor | None = None  # [T, B] the PressCategory of a press, -1 for other actions
    variance_reward: Tensor | None = None  # [T, B] D(s, a) of the action taken (0 if not computed)
    novelty_reward: Tensor | None = None  # [T, B]
    task_rewards: Tensor | None = None  # [T_task, B]
    combined_rewards: Tensor | None = None  # [T_combined, B]
    map_cells: Tensor | None = None  # [C, 3] (room, ns, ew) of each cell of the maps (`cell_maps.CellMaps`)
    map_steps: list[int] = field(default_factory=list)  # the exploration steps of the maps
    curiosity_maps: Tensor | None = None  # [E, B, C] the best action's intrinsic reward per cell
    error_maps: Tensor | None = None  # [E, B, C] the model's joint TV error per cell
    seconds: dict[str, float] = field(default_factory=dict)


def texplore_vanir_config(spec: AgentSpec, config: ExperimentConfig) -> TexploreVanirConfig:
    """The TEXPLORE-VANIR agent of a spec in an experiment (checked by TexploreVanirConfig)."""
    return TexploreVanirConfig(
        forest=spec.forest,
        model=config.model,
        soft_forest=config.soft_forest,
        planner=config.planner,
        **{name: getattr(spec, name) for name in TEXPLORE_VANIR_FIELDS},
    )


def make_agent(spec: AgentSpec, config: ExperimentConfig, env_spec: EnvSpec, trials: int, seed: int) -> Agent:
    """Build the agent of a spec for a batch of `trials` trials."""
    device = config.device
    if spec.kind == "texplore_vanir":
        return TexploreVanirAgent(texplore_vanir_config(spec, config), env_spec, trials, seed, device)
    if spec.kind in ("random", "tabular"):
        model_type = "forest" if spec.kind == "random" else "tabular"
        random_config = RandomAgentConfig(model_type=model_type, model=config.model, forest=spec.forest,
                                          soft_forest=config.soft_forest)
        return RandomAgent(random_config, env_spec, trials, seed, device)
    if spec.kind == "least_taken":
        least_taken = LeastTakenConfig(model=config.model, forest=spec.forest, soft_forest=config.soft_forest)
        return LeastTakenAgent(least_taken, env_spec, trials, seed, device)
    if spec.kind == "iac":
        return IACAgent(config.iac, env_spec, trials, seed, device)
    raise ValueError(f"unknown agent kind {spec.kind!r}; allowed: {', '.join(AGENT_KINDS)}")


def _generator(seed: int, device: str) -> torch.Generator:
    return torch.Generator(device=device).manual_seed(seed)


# Batch k > 0 of an agent offsets its seeds by k * 2**32, past any trial index, so no two batches
# share a stream; batch 0 keeps the agent's seed (one batch runs as before batches existed).
BATCH_SEED_STRIDE = 1 << 32
EXPLORATION_PHASE, COMBINED_PHASE = 0, 1


def agent_seed(seed: int, name: str, phase: int, batch: int = 0) -> int:
    """The seed of a batch of an agent in a phase (EXPLORATION_PHASE, whose task phase goes on
    with its generator, or COMBINED_PHASE): a 62-bit hash of (the experiment's seed, the name's
    CRC-32, the phase), plus batch * BATCH_SEED_STRIDE. Trial b of the batch gets the seed + b,
    so two agents or phases share a stream only if their hashes fall within a batch's reach of
    each other (probability about K * 2^32 / 2^62 per pair, for K batches)."""
    base = int(hash_keys(seed, zlib.crc32(name.encode()), phase)) & ((1 << 62) - 1)
    return base + batch * BATCH_SEED_STRIDE


def batch_sizes(config: ExperimentConfig) -> list[int]:
    """The trials of each batch: num_trials split into trial_batches near-equal parts, larger first."""
    base, extra = divmod(config.num_trials, config.trial_batches)
    return [base + (batch < extra) for batch in range(config.trial_batches)]


def batch_label(name: str, batch: int, config: ExperimentConfig) -> str:
    """How progress bars and messages name a batch: the agent, and its batch when there are several."""
    return name if config.trial_batches == 1 else f"{name} batch {batch}"


# Runs go in inference mode: nothing here needs autograd, and skipping its bookkeeping makes the
# many small tensor operations of a step cheaper (docs/algorithm.md, "Speed").
@torch.inference_mode()
def run_agent(
    spec: AgentSpec, config: ExperimentConfig, domain: Domain, show_progress: bool = True, batch: int = 0,
) -> tuple[AgentRun, Agent]:
    """Run one batch of an agent's trials through exploration, task and combined phases; returns
    the run and the exploring agent (whose model is the learned one). domain: the config's env
    (`experiment_domain`)."""
    sizes = batch_sizes(config)
    if not 0 <= batch < len(sizes):
        raise ValueError(f"batch must be in [0, {len(sizes)}) for trial_batches={config.trial_batches}, got {batch}")
    trials, env_spec = sizes[batch], domain.spec
    label = batch_label(spec.name, batch, config)
    run = AgentRun(spec.name)
    exploring_seed = agent_seed(config.seed, spec.name, EXPLORATION_PHASE, batch)
    generator = _generator(exploring_seed, config.device)
    agent = make_agent(spec, config, env_spec, trials, exploring_seed)
    world = domain.make_world(trials, exploring_seed)

    task_planner = config.task_planner or config.planner
    started = time.perf_counter()
    _explore(agent, trials, label, config, domain, world, generator, run, show_progress)
    run.seconds["exploration"] = time.perf_counter() - started

    if config.task_steps > 0:
        started = time.perf_counter()
        states = world.initial_states(trials, generator) if config.task_reset else run.states[-1]
        reward, reward_range = planned_reward(config, domain, agent.model)
        performer = agent.task_agent(reward, config.task_keep_learning, task_planner, reward_range)
        run.task_rewards = run_phase(performer, world, states, config.task_steps, generator, f"{label} task",
                                     show_progress)
        run.seconds["task"] = time.perf_counter() - started

    if config.combined_steps > 0:
        started = time.perf_counter()
        fresh = make_agent(spec, config, env_spec, trials, agent_seed(config.seed, spec.name, COMBINED_PHASE, batch))
        reward, reward_range = planned_reward(config, domain, fresh.model)
        fresh.set_task(reward, intrinsic=True, learn=True, planner=task_planner, reward_range=reward_range)
        fresh_world = domain.make_world(trials, agent_seed(config.seed, spec.name, COMBINED_PHASE, batch))
        states = fresh_world.initial_states(trials, generator)
        run.combined_rewards = run_phase(fresh, fresh_world, states, config.combined_steps, generator,
                                         f"{label} combined", show_progress)
        run.seconds["combined"] = time.perf_counter() - started
    return run, agent


@torch.inference_mode()  # as run_agent
def run_phase(agent: Agent, world, states: Tensor, steps: int, generator: torch.Generator, label: str = "phase",
              show_progress: bool = True, rewarded: bool = True, on_step=None) -> Tensor:
    """One phase of the paper's protocol: for `steps` steps from states [B, F], the agent acts,
    the world steps, the agent observes (with the world's reward, or 0 where not `rewarded`: the
    exploration phase has no external reward). on_step(step, states, actions, next_states), if
    given, sees every step. An episode that ends starts afresh (`continue_from`) after the agent
    has learned the step it ended on, so states may be where the last phase's episode ended.
    Returns the world's rewards [T, B]."""
    rewards = []
    for step in progress(range(steps), label, enabled=show_progress):
        states = world.continue_from(states)
        actions = agent.act(states, generator)
        next_states, reward = world.step(states, actions, generator)
        agent.observe(states, actions, next_states, reward if rewarded else torch.zeros_like(reward),
                      world.terminated(next_states))
        if on_step is not None:
            on_step(step, states, actions, next_states)
        rewards.append(reward)
        states = next_states
    return torch.stack(rewards) if rewards else torch.zeros(0, states.shape[0], device=states.device)


def merge_runs(runs: list[AgentRun]) -> AgentRun:
    """The batches of one agent as one run: every per-trial table joined along the trial axis, in
    batch order; seconds summed (the compute the batches took, however many ran at once)."""
    if not runs:
        raise ValueError("merge_runs needs at least one run")
    first = runs[0]
    for run in runs[1:]:
        if (run.name, run.accuracy_steps, run.map_steps) != (first.name, first.accuracy_steps, first.map_steps):
            raise ValueError(
                f"cannot merge the batches of different runs: {run.name!r} (accuracy steps {run.accuracy_steps}, "
                f"map steps {run.map_steps}) and {first.name!r} ({first.accuracy_steps}, {first.map_steps})"
            )
    if len(runs) == 1:
        return first

    def joined(name: str) -> Tensor | None:  # [T, B], [T + 1, B, F] or [E, B, C]: trials are dim 1
        return None if getattr(first, name) is None else torch.cat([getattr(run, name) for run in runs], dim=1)

    seconds: dict[str, float] = {}
    for run in runs:
        for phase, value in run.seconds.items():
            seconds[phase] = seconds.get(phase, 0.0) + value
    return AgentRun(
        name=first.name,
        accuracy_steps=list(first.accuracy_steps),
        accuracy_joint=[torch.cat(parts) for parts in zip(*(run.accuracy_joint for run in runs), strict=True)],
        accuracy_per_feature=[
            torch.cat(parts) for parts in zip(*(run.accuracy_per_feature for run in runs), strict=True)
        ],
        **{name: joined(name) for name in ("states", "actions", "press_category", "variance_reward", "novelty_reward",
                                           "task_rewards", "combined_rewards", "curiosity_maps", "error_maps")},
        map_cells=first.map_cells,
        map_steps=list(first.map_steps),
        seconds=seconds,
    )


def _explore(agent, trials, label, config, domain: Domain, world, generator, run, show_progress) -> None:
    """The exploration phase with no external reward: the trajectory, the intrinsic rewards of the
    actions taken, the model's accuracy every evaluation_interval and, on Light World, every press
    by category and the cell maps every cell_map_interval."""
    states = world.initial_states(trials, generator)
    trajectory, actions_taken, press, variance, novelty = [states], [], [], [], []
    zero_reward = torch.zeros(trials, device=states.device)
    light_world = domain.light_world
    cell_maps = CellMaps(light_world) if light_world is not None and config.cell_map_interval > 0 else None
    curiosity_maps, error_maps = [], []

    def draw_maps(step: int) -> None:
        error = cell_maps.model_error(agent)
        if error is None:  # an agent without a model has nothing to draw
            return
        run.map_steps.append(step)
        error_maps.append(error)
        curiosity = cell_maps.curiosity(agent, trials)
        if curiosity is not None:
            curiosity_maps.append(curiosity)

    def evaluate(step: int) -> None:
        if agent.model is None:
            return
        scores = domain.probe.accuracy(agent.model)
        run.accuracy_steps.append(step)
        run.accuracy_joint.append(scores["joint"])
        run.accuracy_per_feature.append(scores["per_feature"])

    def record(step: int, states: Tensor, actions: Tensor, next_states: Tensor) -> None:
        if light_world is not None:
            pressed = actions == light_world.action_names.index("press")
            press.append(torch.where(pressed, light_world.press_category(states), -1))
        log = agent.step_log()
        variance.append(log.get("variance_reward", zero_reward))
        novelty.append(log.get("novelty_reward", zero_reward))
        trajectory.append(next_states)
        actions_taken.append(actions)
        if (step + 1) % config.evaluation_interval == 0:
            evaluate(step + 1)
        if cell_maps is not None and (step + 1) % config.cell_map_interval == 0:
            draw_maps(step + 1)

    evaluate(0)
    if cell_maps is not None:
        draw_maps(0)
    # No external reward to plan for; a model that learns the reward (model.reward_model) is shown it.
    run_phase(agent, world, states, config.exploration_steps, generator, f"{label} explore", show_progress,
              rewarded=config.model.reward_model, on_step=record)
    run.states = torch.stack(trajectory)
    if error_maps:
        run.map_cells, run.error_maps = cell_maps.cells, torch.stack(error_maps)
        run.curiosity_maps = torch.stack(curiosity_maps) if curiosity_maps else None
    if actions_taken:
        run.actions = torch.stack(actions_taken)
        run.press_category = torch.stack(press) if press else None
        run.variance_reward, run.novelty_reward = torch.stack(variance), torch.stack(novelty)


@dataclass
class ExperimentReferences:
    """Numbers every agent of an experiment is compared with (None where the env does not give them)."""

    optimal_task_reward: float | None
    """the exact optimal expected task reward over task_steps steps from the start (value
    iteration; Light World and the factored toy-text envs)."""
    optimal_combined_reward: float | None
    """the same over combined_steps steps."""
    exact_marginals_joint_accuracy: float | None
    """the joint accuracy of the true per-feature marginals (`ExactMarginalModel`; envs with an exact model)."""
    exact_accuracy: bool = True
    """whether the accuracies are the paper's exact 1 - TV (else held-out probabilities, `vanir_torch.domain`)."""


def references(config: ExperimentConfig, domain: Domain) -> ExperimentReferences:
    exact_marginals = None
    if domain.exact_world is not None:
        exact_marginals = domain.probe.accuracy(ExactMarginalModel(domain.exact_world, 1))["joint"][0].item()
    def optimum(steps: int) -> float | None:
        if domain.optimal_reward is None:
            return None
        return domain.optimal_reward(steps) if steps > 0 else 0.0

    return ExperimentReferences(optimum(config.task_steps), optimum(config.combined_steps), exact_marginals,
                                domain.exact_accuracy)


PRESS_CATEGORY_NAMES = tuple(category.name.lower() for category in PressCategory)
