"""Environments for vanir-torch, registered with gymnasium on import."""

from gymnasium.envs.registration import register, registry

if "vanir/LightWorld-v0" not in registry:
    register(id="vanir/LightWorld-v0", entry_point="envs.lightworld:LightWorldEnv")
