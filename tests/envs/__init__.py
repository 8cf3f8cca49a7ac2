"""Example user environments, registered on import: the way a user's package makes its envs known to rltab.

A config names this module in ``env.import: [tests.envs]`` (run from the repository root).
"""

from gymnasium.envs.registration import register, registry

PLAIN_GRID_ID = "rltab_examples/PlainGrid-v0"
SLIPPERY_CHAIN_ID = "rltab_examples/SlipperyChain-v0"
BROKEN_ID = "rltab_examples/BrokenCounter-v0"
HIDDEN_CHAIN_ID = "rltab_examples/HiddenChain-v0"

if PLAIN_GRID_ID not in registry:
    register(id=PLAIN_GRID_ID, entry_point="tests.envs.plain_grid:PlainGrid", max_episode_steps=50)
if SLIPPERY_CHAIN_ID not in registry:
    register(id=SLIPPERY_CHAIN_ID, entry_point="tests.envs.chain:SlipperyChain", max_episode_steps=40)
if BROKEN_ID not in registry:
    register(id=BROKEN_ID, entry_point="tests.envs.broken:BrokenCounter", max_episode_steps=20)
if HIDDEN_CHAIN_ID not in registry:
    register(id=HIDDEN_CHAIN_ID, entry_point="tests.envs.chain:HiddenChain", max_episode_steps=40)
