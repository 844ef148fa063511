"""LeRobot's async-inference policy server, serving SDP: ``lerobot-sdp-policy-server``.

    lerobot-sdp-policy-server --host=0.0.0.0 --port=8080 --fps=10 --inference_latency=0.0

The flags are LeRobot's ``PolicyServerConfig``'s; the robot side is LeRobot's own
``python -m lerobot.async_inference.robot_client --policy_type=sdp --pretrained_name_or_path=...``.
These things differ from ``python -m lerobot.async_inference.policy_server``, and nothing else:

* ``sdp`` is accepted: LeRobot's server checks the client's policy type against a fixed list and
  never loads plugins; this module is the plugin, so it is loaded.
* SDP conditions on ``n_obs_steps`` observations. LeRobot's server calls
  ``predict_action_chunk`` on the latest one alone, so here each observation is first pushed
  into the policy's history queues, as ``select_action`` does
  (:meth:`~lerobot_sdp.modeling_sdp.SpikingDiffusionPolicy.predict_action_chunk_online`);
  a client's ``Ready`` starts a new history.
* Only image SDPs are served. LeRobot's robot client sends ``observation.state`` and camera
  images, never ``observation.environment_state``, so a keypoint SDP (Push-T's) is refused
  when the client names it, not at every chunk; so is one that takes an image no client camera
  gives (after the client's ``rename_map``).
* A client's ``rename_map`` reaches the images too: LeRobot's server resizes each camera image
  to the policy's image feature of the camera's own key, before the rename, so a camera renamed
  onto the policy's key (e.g. ``observation.images.top`` -> Push-T's ``observation.image``)
  would not be found; here the policy's image features are looked up under the client's keys.
"""

import pickle
from concurrent import futures

import draccus
import grpc
from lerobot.async_inference import policy_server as lerobot_server
from lerobot.async_inference.configs import PolicyServerConfig
from lerobot.transport import services_pb2_grpc  # type: ignore

from lerobot_sdp.modeling_sdp import SpikingDiffusionPolicy


class SDPPolicyServer(lerobot_server.PolicyServer):
    """LeRobot's ``PolicyServer`` with ``sdp`` accepted and SDP's observation history kept."""

    def __init__(self, config: PolicyServerConfig):
        # SendPolicyInstructions reads this module global of LeRobot's server
        if "sdp" not in lerobot_server.SUPPORTED_POLICIES:
            lerobot_server.SUPPORTED_POLICIES = [*lerobot_server.SUPPORTED_POLICIES, "sdp"]
        self.rename_map: dict[str, str] = {}
        super().__init__(config)

    @property
    def policy_image_features(self):
        """The policy's image features under the client's camera keys (before its ``rename_map``)."""
        features = self.policy.config.image_features
        client_key = {new: old for old, new in self.rename_map.items()}
        return {client_key.get(key, key): feature for key, feature in features.items()}

    def SendPolicyInstructions(self, request, context):  # noqa: N802 (gRPC's method name)
        specs = pickle.loads(request.data)  # nosec: LeRobot's own protocol; its server checks the type
        self.rename_map = dict(getattr(specs, "rename_map", None) or {})
        reply = super().SendPolicyInstructions(request, context)
        if isinstance(self.policy, SpikingDiffusionPolicy):
            try:
                self._check_inputs()
            except ValueError:
                self.policy = None
                raise
            self.policy.reset()
        return reply

    def _check_inputs(self) -> None:
        """Refuse, at the client's instructions, a policy its observations cannot feed."""
        if self.policy.config.env_state_feature is not None:
            shape = tuple(self.policy.config.env_state_feature.shape)
            raise ValueError(
                f"this SDP takes `observation.environment_state` (shape {shape}), which LeRobot's "
                "robot client never sends (it sends observation.state and camera images): serve an "
                "image SDP, or run this one in simulation with lerobot-eval."
            )
        cameras = [
            key
            for key, feature in self.lerobot_features.items()
            if key.startswith("observation.images.") and feature.get("dtype") in ("image", "video")
        ]
        given = {self.rename_map.get(key, key) for key in cameras}
        for key in self.policy.config.image_features:
            if key not in given:
                raise ValueError(
                    f"this SDP takes the image `{key}`, which none of the client's cameras "
                    f"({', '.join(cameras) or 'none'}) gives: name a camera so that its key is `{key}`, "
                    "or map one onto it with the client's rename_map."
                )

    def _reset_server(self) -> None:
        super()._reset_server()
        if isinstance(self.policy, SpikingDiffusionPolicy):
            self.policy.reset()  # a new client: a new observation history

    def _get_action_chunk(self, observation):
        if not isinstance(self.policy, SpikingDiffusionPolicy):
            return super()._get_action_chunk(observation)
        chunk = self.policy.predict_action_chunk_online(observation)
        return chunk[:, : self.actions_per_chunk, :]


def start_server(config: PolicyServerConfig, max_workers: int = 4) -> tuple[grpc.Server, SDPPolicyServer]:
    """Start the gRPC server (as LeRobot's ``serve`` does) and return it without blocking."""
    servicer = SDPPolicyServer(config)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=max_workers))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
    port = server.add_insecure_port(f"{config.host}:{config.port}")
    if port == 0:
        raise OSError(
            f"cannot bind the policy server to {config.host}:{config.port} (in use or not an address)"
        )
    servicer.logger.info(f"SDP policy server started on {config.host}:{port}")
    server.start()
    return server, servicer


@draccus.wrap()
def serve(config: PolicyServerConfig) -> None:
    server, servicer = start_server(config)
    server.wait_for_termination()
    servicer.logger.info("Server terminated")


def main() -> None:
    serve()


if __name__ == "__main__":
    main()
