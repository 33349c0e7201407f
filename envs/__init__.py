"""Environments for vanir-torch, registered with gymnasium on import (also on `import vanir_torch`):
Light World (`envs.lightworld`) and gymnasium's toy-text envs in factored form (`envs.toy_text`)."""

from gymnasium.envs.registration import register, registry

LIGHT_WORLD_ID = "vanir/LightWorld-v0"
FACTORED_TAXI_ID = "vanir/FactoredTaxi-v0"
FACTORED_FROZEN_LAKE_ID = "vanir/FactoredFrozenLake-v0"
FACTORED_CLIFF_WALKING_ID = "vanir/FactoredCliffWalking-v0"

# Each with the time limit gymnasium registers for the env it wraps (FrozenLake's 4 x 4 map's).
_REGISTRATIONS = (
    (LIGHT_WORLD_ID, "envs.lightworld:LightWorldEnv", None),
    (FACTORED_TAXI_ID, "envs.toy_text:factored_taxi", 200),
    (FACTORED_FROZEN_LAKE_ID, "envs.toy_text:factored_frozen_lake", 100),
    (FACTORED_CLIFF_WALKING_ID, "envs.toy_text:factored_cliff_walking", None),
)
for env_id, entry_point, max_episode_steps in _REGISTRATIONS:
    if env_id not in registry:
        register(id=env_id, entry_point=entry_point, max_episode_steps=max_episode_steps)
