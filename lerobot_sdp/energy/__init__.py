"""Energy accounting of SDP from measured firing rates (the paper's Eq. 12-14, Fig. 9).

:mod:`~lerobot_sdp.energy.counting` counts the operations of a denoiser pass,
:mod:`~lerobot_sdp.energy.report` prices them, :mod:`~lerobot_sdp.energy.figures` draws them and
:mod:`~lerobot_sdp.energy.cli` is ``lerobot-sdp-energy``.
"""

from lerobot_sdp.energy.counting import LayerCount, OperationCounter, count_ann_twin, spike_input_layers
from lerobot_sdp.energy.report import ENERGY_PRESETS_PJ, EnergyReport, measure_energy, resolve_energy

__all__ = [
    "ENERGY_PRESETS_PJ",
    "EnergyReport",
    "LayerCount",
    "OperationCounter",
    "count_ann_twin",
    "measure_energy",
    "resolve_energy",
    "spike_input_layers",
]
