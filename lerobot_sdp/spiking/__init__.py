"""SDP's spiking building blocks: surrogate gradients and the multi-step LIF neuron with LCMT."""

from lerobot_sdp.spiking.lif import RESETS, LIFNode, stagger_offsets, threshold_from_m
from lerobot_sdp.spiking.surrogate import SURROGATES, Surrogate, SurrogateSpike, make_surrogate

__all__ = [
    "RESETS",
    "SURROGATES",
    "LIFNode",
    "Surrogate",
    "SurrogateSpike",
    "make_surrogate",
    "stagger_offsets",
    "threshold_from_m",
]
