"""lerobot-sdp: the Spiking Diffusion Policy (Hou et al.) as a LeRobot policy plugin.

Importing this package registers the ``"sdp"`` policy type and the ``"robosuite"`` env type
with LeRobot (robosuite itself is imported only when an env is made).
"""

from lerobot_sdp.configuration_sdp import SpikingDiffusionConfig
from lerobot_sdp.envs.robosuite_env import RobosuiteEnv
from lerobot_sdp.modeling_sdp import SpikingDiffusionPolicy
from lerobot_sdp.processor_sdp import make_sdp_pre_post_processors
from lerobot_sdp.spiking.lif import LIFNode
from lerobot_sdp.spiking_unet import SpikingConditionalUnet1d

__all__ = [
    "LIFNode",
    "RobosuiteEnv",
    "SpikingConditionalUnet1d",
    "SpikingDiffusionConfig",
    "SpikingDiffusionPolicy",
    "make_sdp_pre_post_processors",
]
