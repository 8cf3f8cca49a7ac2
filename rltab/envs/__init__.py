"""Environments: rltab's own GridWorld, registered as ``rltab/GridWorld-v0``."""

from gymnasium.envs.registration import register, registry

GRIDWORLD_ID = "rltab/GridWorld-v0"

if GRIDWORLD_ID not in registry:
    register(id=GRIDWORLD_ID, entry_point="rltab.envs.gridworld:GridWorld", max_episode_steps=100)
