"""Environments: rltab's own GridWorld (``rltab/GridWorld-v0``) and MDPs given as arrays (``rltab/MDP-v0``)."""

from gymnasium.envs.registration import register, registry

from rltab.envs.mdp import TabularMDP

GRIDWORLD_ID = "rltab/GridWorld-v0"
MDP_ID = "rltab/MDP-v0"

if GRIDWORLD_ID not in registry:
    register(id=GRIDWORLD_ID, entry_point="rltab.envs.gridworld:GridWorld", max_episode_steps=100)
if MDP_ID not in registry:
    register(id=MDP_ID, entry_point="rltab.envs.mdp:TabularMDP")

__all__ = ["GRIDWORLD_ID", "MDP_ID", "TabularMDP"]
