"""lerobot-sdp: the Spiking Diffusion Policy (Hou et al.) as a LeRobot policy plugin.

Importing this package registers the ``"sdp"`` policy type with LeRobot.
"""

from lerobot_sdp.configuration_sdp import SpikingDiffusionConfig
from lerobot_sdp.modeling_sdp import SpikingDiffusionPolicy
from lerobot_sdp.neuron import LIFNode
from lerobot_sdp.processor_sdp import make_sdp_pre_post_processors
from lerobot_sdp.spiking_unet import SpikingConditionalUnet1d

__all__ = [
    "LIFNode",
    "SpikingConditionalUnet1d",
    "SpikingDiffusionConfig",
    "SpikingDiffusionPolicy",
    "make_sdp_pre_post_processors",
]
