"""Environments for vanir-torch, registered with gymnasium on import (also on `import vanir_torch`)."""

from gymnasium.envs.registration import register, registry

LIGHT_WORLD_ID = "vanir/LightWorld-v0"

if LIGHT_WORLD_ID not in registry:
    register(id=LIGHT_WORLD_ID, entry_point="envs.lightworld:LightWorldEnv")
