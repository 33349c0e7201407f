"""TEXPLORE-VANIR (paper section 3): learn a factored forest model, plan on it with UCT for the
variance and novelty rewards (plus any task reward), act, add the experience, refit, repeat."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from vanir_torch.agents.base import Agent, ForestType, check_forest_type, make_forest_model
from vanir_torch.environment import EnvSpec
from vanir_torch.model.base import TransitionModel
from vanir_torch.model.factored import FactoredModelConfig
from vanir_torch.model.soft import SoftForestConfig
from vanir_torch.planner import PlannerConfig, UCTPlanner
from vanir_torch.rewards import REWARD_SCALES, RewardScale, RewardWeights, planning_reward
from vanir_torch.seen import SeenStateActions
from vanir_torch.simulator import ExternalReward, LearnedModelSimulator

# A slot holds a state-action's prediction and rewards: about 2.3 KB per trial for a dependent Light
# World model (16 outcomes of 17 features), so 2**16 slots are about 4.5 GB at B = 30.
MAX_PREDICTION_CACHE = 1 << 16


@dataclass(frozen=True)
class TexploreVanirConfig:
    """Hyperparameters of TEXPLORE-VANIR; v and n are the paper's reward coefficients."""

    variance_weight: float = 1.0
    """v, the coefficient of the variance reward D(s, a)."""
    novelty_weight: float = 3.0
    """n, the coefficient of the novelty reward delta(s, a); (v, n) = (1, 3) is the paper's best."""
    external_weight: float = 1.0
    """the coefficient of a task's external reward in the planning reward (the task and combined
    phases): how much a unit of the env's reward is worth against intrinsic rewards in [0, 1]."""
    forest: ForestType = "hard"
    """the trees of every feature's forest: "hard" (C4.5-style, paper) or "soft" (them, tests as sigmoids)."""
    reward_scale: RewardScale = "texplore_code"
    """"texplore_code" (authors' scaling, both rewards in [0, 1]) or "literal" (paper eqs. 3, 5)."""
    model: FactoredModelConfig = field(default_factory=FactoredModelConfig)
    """the factored forest model (trees per forest, sample rate w, refit policy)."""
    soft_forest: SoftForestConfig = field(default_factory=SoftForestConfig)
    """the soft trees' temperature and pruning, used when forest = "soft"."""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    """the UCT planning budget and constants."""
    replan_on_change: bool = True
    """clear a trial's UCT values when its model or intrinsic reward changes (False: keep them and
    cap the counts, as the authors' code does; their stale intrinsic values then hold the agent in
    explored places: 19 vs 63 distinct states in 200 steps, measured in docs/algorithm.md)."""
    prediction_cache: int = 4096
    """slots per trial caching the model's answer per (state, action) between model changes (0: off;
    raised to a power of two, and to at least 2 x planner.queries_per_plan so that a decision fits)."""

    def __post_init__(self) -> None:
        RewardWeights(self.variance_weight, self.novelty_weight, self.external_weight)  # validates the weights
        check_forest_type(self.forest)
        if self.reward_scale not in REWARD_SCALES:
            raise ValueError(f"reward_scale must be one of {', '.join(REWARD_SCALES)}, got {self.reward_scale!r}")
        if not 0 <= self.prediction_cache <= MAX_PREDICTION_CACHE:
            raise ValueError(f"prediction_cache must be in [0, {MAX_PREDICTION_CACHE}] (0: off), "
                             f"got {self.prediction_cache}")
        if self.variance_weight > 0 and self.model.num_trees < 2:
            raise ValueError(f"the variance reward needs model.num_trees >= 2, got {self.model.num_trees}")


class TexploreVanirAgent(Agent):
    """B TEXPLORE-VANIR agents: one forest model, seen set and UCT value table per trial.

    Given a `model` (and its `seen` set: None keeps none, for an agent without the novelty
    reward), the agent plans on it instead of making its own: how any learned model is planned on
    for a task (`planning_agent`)."""

    def __init__(
        self,
        config: TexploreVanirConfig,
        spec: EnvSpec,
        num_trials: int,
        seed: int,
        device: torch.device | str = "cpu",
        model: TransitionModel | None = None,
        seen: SeenStateActions | None = None,
    ) -> None:
        self.config, self.spec, self.num_trials = config, spec, num_trials
        self.device = torch.device(device)
        if model is None:
            model = make_forest_model(config.model, spec, num_trials, seed, self.device, config.forest,
                                      config.soft_forest)
            seen = SeenStateActions(num_trials, spec.num_features, config.model.max_experiences, self.device,
                                    num_actions=spec.num_actions)
        self.model, self.seen = model, seen
        self.learning = True
        self._last_log: dict[str, Tensor] = {}
        self.set_task(external_reward=None, intrinsic=True, learn=True)

    def set_task(self, external_reward: ExternalReward | None, intrinsic: bool, learn: bool,
                 planner: PlannerConfig | None = None, reward_range: float = 1.0) -> None:
        """Plan for v * D + n * delta (if intrinsic) + external with `planner`'s budget (default
        config.planner); a new reward starts a new value table."""
        config = self.config
        self.intrinsic = intrinsic
        self.planner_config = planner if planner is not None else config.planner
        weights = RewardWeights(
            variance=config.variance_weight if intrinsic else 0.0,
            novelty=config.novelty_weight if intrinsic else 0.0,
            external=config.external_weight,
        )
        self.simulator = LearnedModelSimulator(
            self.model, self.seen, weights, self.spec.feature_low.to(self.device),
            self.spec.feature_high.to(self.device), config.reward_scale, external_reward,
            external_reward_range=reward_range, cache_capacity=self._cache_capacity(),
            out_of_range=self.planner_config.out_of_range,
        )
        self.planner = UCTPlanner(self.planner_config, self.num_trials, self.spec.num_actions, self.device)
        self.learning = learn

    def task_agent(self, external_reward: ExternalReward, learn: bool, planner: PlannerConfig,
                   reward_range: float = 1.0) -> Agent:
        """This agent, planning for the task reward alone."""
        self.set_task(external_reward, intrinsic=False, learn=learn, planner=planner,
                      reward_range=reward_range)
        return self

    def _cache_capacity(self) -> int:
        """`prediction_cache`, raised so that one decision's queries fit in the half a table fills
        (0 for a model that does not cache its predictions)."""
        if self.config.prediction_cache == 0 or not self.model.caches_predictions:
            return 0
        needed = max(self.config.prediction_cache, 2 * self.planner_config.queries_per_plan)
        return 1 << (needed - 1).bit_length()

    def plan(self, states: Tensor, generator: torch.Generator) -> None:
        """Spend one planning budget from states [B, F] on the current model."""
        if self.simulator.cache is not None:
            self.simulator.cache.make_room(self.planner_config.queries_per_plan)
        self.planner.make_room()
        self.planner.plan(self.simulator, states, generator)

    def intrinsic_reward(self, states: Tensor, actions: Tensor) -> Tensor | None:
        """v * D + n * delta of state-actions [B, S] on the current model (the exploration weights
        whatever the phase; None when both are 0)."""
        config = self.config
        if config.variance_weight == 0 and config.novelty_weight == 0:
            return None
        weights = RewardWeights(variance=config.variance_weight, novelty=config.novelty_weight, external=0.0)
        simulator = LearnedModelSimulator(self.model, self.seen, weights, self.spec.feature_low.to(self.device),
                                          self.spec.feature_high.to(self.device), config.reward_scale)
        intrinsic = simulator.intrinsic_rewards(states, actions)
        return planning_reward(weights, intrinsic.variance, intrinsic.novelty, torch.zeros_like(intrinsic.variance))

    def act(self, states: Tensor, generator: torch.Generator) -> Tensor:
        self.plan(states, generator)
        actions = self.planner.greedy_actions(states)
        intrinsic = self.simulator.intrinsic_rewards(states[:, None], actions[:, None])
        self._last_log = {"variance_reward": intrinsic.variance[:, 0], "novelty_reward": intrinsic.novelty[:, 0]}
        return actions

    def observe(self, states: Tensor, actions: Tensor, next_states: Tensor, rewards: Tensor,
                terminated: Tensor | None = None) -> None:
        if not self.learning:
            return
        self.model.add(states, actions, next_states, terminated, rewards)
        if self.seen is not None:
            new_pair = self.seen.add(states, actions)
        else:
            new_pair = torch.zeros_like(actions, dtype=torch.bool)
        changed = self.model.fit()
        self.simulator.on_model_change(changed)
        self.simulator.on_experience(states, actions, new_pair)  # the caches that are still valid
        # The novelty reward changes with every new state-action even when no tree does.
        reward_changed = changed | (new_pair & (self.simulator.weights.novelty > 0))
        # Stale intrinsic values hold an agent in explored places (replan_on_change); a task's
        # fixed reward keeps its values, the counts capped so that UCB looks again (the authors').
        if self.config.replan_on_change and self.intrinsic:
            self.planner.reset(reward_changed)
        else:
            self.planner.on_model_change(reward_changed)

    def step_log(self) -> dict[str, Tensor]:
        return self._last_log


def planning_agent(model: TransitionModel, spec: EnvSpec, planner: PlannerConfig, device: torch.device | str = "cpu",
                   seen: SeenStateActions | None = None) -> TexploreVanirAgent:
    """An agent that plans on a learned `model` with UCT and no intrinsic reward (set its task
    with `task_agent`): how a model of any agent is used for a task (paper section 4)."""
    config = TexploreVanirConfig(variance_weight=0.0, novelty_weight=0.0, planner=planner)
    return TexploreVanirAgent(config, spec, model.num_trials, seed=0, device=device, model=model, seen=seen)
