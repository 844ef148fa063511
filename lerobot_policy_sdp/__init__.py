"""LeRobot plugin entry point.

LeRobot imports every installed distribution whose name starts with ``lerobot_policy_``
(``lerobot.utils.import_utils.register_third_party_plugins``); importing this module
registers the ``"sdp"`` policy. The implementation lives in :mod:`lerobot_sdp`.
"""

from lerobot_sdp import *  # noqa: F403
from lerobot_sdp import __all__  # noqa: F401
