"""Environments: RoboMimic's tasks through robosuite as the ``robosuite`` env type, and their scripted demonstrations."""

from lerobot_sdp.envs.robosuite_env import RobosuiteEnv

__all__ = ["RobosuiteEnv"]
