"""SDP through LeRobot's async inference: lerobot-sdp-policy-server on localhost, driven by the
gRPC calls LeRobot's RobotClient makes (Ready, SendPolicyInstructions, SendObservations, GetActions)."""

import os
import pickle
import socket
import subprocess
import sys
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
import torch
from lerobot.async_inference.configs import PolicyServerConfig
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import send_bytes_in_chunks
from lerobot.utils.feature_utils import hw_to_dataset_features

from lerobot_sdp import SpikingDiffusionPolicy, make_sdp_pre_post_processors
from lerobot_sdp.policy_server import start_server

from .conftest import small_config

IMAGE = (3, 64, 64)
ACTION_LOW, ACTION_HIGH = 100.0, 500.0  # unnormalized actions lie here, normalized ones in [-1, 1]
STATE_LOW, STATE_HIGH = 0.0, 600.0


def _save_image_sdp(folder):
    """An image SDP checkpoint with its processors, as lerobot-train leaves one."""
    config = small_config(
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
            "observation.images.front": PolicyFeature(FeatureType.VISUAL, IMAGE),
        },
        crop_shape=None,
        n_action_steps=8,
    )
    stats = {
        "observation.state": {"min": torch.full((2,), STATE_LOW), "max": torch.full((2,), STATE_HIGH)},
        "observation.images.front": {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)},
        "action": {"min": torch.full((2,), ACTION_LOW), "max": torch.full((2,), ACTION_HIGH)},
    }
    torch.manual_seed(0)
    SpikingDiffusionPolicy(config).save_pretrained(folder)
    for pipeline in make_sdp_pre_post_processors(config, dataset_stats=stats):
        pipeline.save_pretrained(folder)
    return config


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _robot_observation(step: int) -> dict:
    """What a robot's get_observation() returns, plus the task the client adds."""
    rng = np.random.default_rng(step)
    return {
        "x.pos": 100.0 + 50 * step,
        "y.pos": 300.0,
        "front": rng.integers(0, 256, size=(IMAGE[1], IMAGE[2], 3), dtype=np.uint8),
        "task": "push the block",
    }


def _robot_features(camera: str) -> dict:
    """The dataset features a client builds for a robot with two motors and one camera."""
    return hw_to_dataset_features(
        {"x.pos": float, "y.pos": float, camera: (IMAGE[1], IMAGE[2], 3)}, "observation", use_video=False
    )


LEROBOT_FEATURES = _robot_features("front")


@pytest.fixture
def server():
    config = PolicyServerConfig(host="127.0.0.1", port=_free_port(), fps=10, inference_latency=0.0)
    grpc_server, servicer = start_server(config)
    channel = grpc.insecure_channel(f"127.0.0.1:{config.port}")
    yield services_pb2_grpc.AsyncInferenceStub(channel), servicer, config
    channel.close()
    grpc_server.stop(grace=None)


def _instruct(stub, folder, policy_type="sdp", actions_per_chunk=6, features=None, rename_map=None):
    specs = RemotePolicyConfig(
        policy_type, str(folder), features or LEROBOT_FEATURES, actions_per_chunk, "cpu", rename_map or {}
    )
    stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(specs)))


def _chunk_for(stub, step: int, camera="front"):
    observation = _robot_observation(step)
    observation[camera] = observation.pop("front")
    obs = TimedObservation(timestamp=time.time(), timestep=step, observation=observation, must_go=True)
    stub.SendObservations(send_bytes_in_chunks(pickle.dumps(obs), services_pb2.Observation, silent=True))
    reply = stub.GetActions(services_pb2.Empty())
    assert reply.data, "the server sent no actions (it logs the error as 'Error in StreamActions')"
    return obs, pickle.loads(reply.data)


def test_the_server_serves_sdp_with_its_processors_and_its_observation_history(tmp_path, server):
    stub, servicer, config = server
    _save_image_sdp(tmp_path)
    stub.Ready(services_pb2.Empty())
    _instruct(stub, tmp_path)
    assert isinstance(servicer.policy, SpikingDiffusionPolicy)
    seen = []  # the normalized state history each chunk is conditioned on
    prepare = servicer.policy.diffusion._prepare_global_conditioning
    servicer.policy.diffusion._prepare_global_conditioning = lambda b: (
        seen.append(b["observation.state"]),
        prepare(b),
    )[1]

    for step in range(3):
        obs, actions = _chunk_for(stub, step)
        assert [a.get_timestep() for a in actions] == list(range(step, step + 6))
        times = [a.get_timestamp() - obs.get_timestamp() for a in actions]
        assert times == pytest.approx([i * config.environment_dt for i in range(6)])
        values = torch.stack([a.get_action() for a in actions])
        assert values.shape == (6, 2) and torch.isfinite(values).all()
        # the postprocessor unnormalized them: [-1, 1] (clipped samples) maps to [100, 500]
        assert ((values >= ACTION_LOW - 1e-3) & (values <= ACTION_HIGH + 1e-3)).all(), values
        assert (values > 1.0).any()

    def normalized_x(step):
        return 2 * (100.0 + 50 * step - STATE_LOW) / (STATE_HIGH - STATE_LOW) - 1

    assert [tuple(s.shape) for s in seen] == [(1, 2, 2)] * 3  # n_obs_steps observations, not one
    assert seen[0][0, :, 0].tolist() == pytest.approx([normalized_x(0)] * 2)  # the first fills the history
    assert seen[2][0, :, 0].tolist() == pytest.approx([normalized_x(1), normalized_x(2)])

    stub.Ready(services_pb2.Empty())  # a new client: a new history
    _chunk_for(stub, 5)
    assert seen[3][0, :, 0].tolist() == pytest.approx([normalized_x(5)] * 2)


def test_a_keypoint_sdp_is_refused_when_the_client_names_it(tmp_path, server):
    stub, servicer, _ = server
    config = small_config()  # Push-T keypoints: observation.environment_state
    SpikingDiffusionPolicy(config).save_pretrained(tmp_path)
    stats = {
        key: {"min": torch.zeros(feature.shape), "max": torch.ones(feature.shape)}
        for key, feature in {**config.input_features, **config.output_features}.items()
    }
    for pipeline in make_sdp_pre_post_processors(config, dataset_stats=stats):
        pipeline.save_pretrained(tmp_path)
    stub.Ready(services_pb2.Empty())
    with pytest.raises(grpc.RpcError, match="observation.environment_state"):
        _instruct(stub, tmp_path)
    assert servicer.policy is None


def test_a_camera_renamed_onto_the_policys_image_key_is_served(tmp_path, server):
    """LeRobot's server resizes by the camera's own key, before the client's rename_map."""
    stub, servicer, _ = server
    _save_image_sdp(tmp_path)
    features = _robot_features("top")
    stub.Ready(services_pb2.Empty())
    _instruct(
        stub, tmp_path, features=features, rename_map={"observation.images.top": "observation.images.front"}
    )
    seen = []
    encode = servicer.policy.diffusion._prepare_global_conditioning
    servicer.policy.diffusion._prepare_global_conditioning = lambda b: (seen.append(b), encode(b))[1]
    _, actions = _chunk_for(stub, 0, camera="top")
    assert len(actions) == 6
    image = seen[0]["observation.images"]  # (B, n_obs_steps, cameras, C, H, W), normalized
    sent = torch.as_tensor(_robot_observation(0)["front"]).permute(2, 0, 1).float() / 255
    assert torch.allclose(image[0, -1, 0], (sent - 0.5) / 0.25, atol=1e-5)


def test_an_image_no_camera_gives_is_refused_at_the_instructions(tmp_path, server):
    stub, servicer, _ = server
    _save_image_sdp(tmp_path)
    features = _robot_features("wrist")
    stub.Ready(services_pb2.Empty())
    with pytest.raises(grpc.RpcError, match=r"image `observation.images.front`.*observation.images.wrist"):
        _instruct(stub, tmp_path, features=features)
    assert servicer.policy is None


def test_the_command_line_server_answers_a_client():
    port = _free_port()
    exe = Path(sys.executable).with_name("lerobot-sdp-policy-server")
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    proc = subprocess.Popen(
        [exe, "--host=127.0.0.1", f"--port={port}"], env=env, stderr=subprocess.PIPE, text=True
    )
    try:
        channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        grpc.channel_ready_future(channel).result(timeout=180)  # the import is slow on a busy machine
        services_pb2_grpc.AsyncInferenceStub(channel).Ready(services_pb2.Empty())
        channel.close()
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=30)
    assert f"SDP policy server started on 127.0.0.1:{port}" in err
