"""highway-env scenarios of saber-sim; importing this package registers them with gymnasium."""

from __future__ import annotations

import gymnasium as gym

from envs.divided_highway import DividedHighwayEnv

SABER_SIM = True  #: marks the package as saber-sim's (checked by saber_sim on import)
ENV_ID = "saber/DividedHighway-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="envs.divided_highway:DividedHighwayEnv")

__all__ = ["DividedHighwayEnv", "ENV_ID"]
