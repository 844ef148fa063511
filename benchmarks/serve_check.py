"""A trained image SDP served by ``lerobot-sdp-policy-server`` against ``select_action``, and its latency.

    python -m benchmarks.serve_check --policy.path=<image SDP checkpoint> \\
        --dataset.repo_id=local/pusht_image --dataset.root=outputs/data/pusht_image \\
        --output benchmarks/results/serve/serve_check.json

The server runs on localhost in this process and is driven by the gRPC calls LeRobot's
``RobotClient`` makes. For each of ``--starts`` frames of the dataset (spread over it, a new client
each), the client sends the frame as a robot sends one (the agent position as two motors, the
camera image as uint8 height x width x 3, mapped onto the policy's image key with ``rename_map``)
and the server answers one chunk of ``n_action_steps`` actions. The same checkpoint loaded here
with its processors gives ``n_action_steps`` actions by ``select_action`` on that frame, from the
same noise (torch's seed before each). The check reports the largest difference between the two.

Then the chunk latency at batch 1, encoder included, ``--chunks`` times: the policy's
``predict_action_chunk_online`` (the server's call: one new frame, its history from the queues)
alone and the served round trip (``SendObservations`` + ``GetActions``), p50 and p99 against the
control budget ``n_action_steps / fps``. Time it on an idle machine.
"""

import argparse
import json
import pickle
import socket
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from benchmarks.common import provenance
from benchmarks.latency import percentile

CAMERA = "top"  # the client's camera name; its key observation.images.top is renamed onto the policy's


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _frames(repo_id: str, root: str | None, starts: int, image_key: str) -> list[dict]:
    """``starts`` frames spread over the dataset: the agent position and the uint8 HWC image."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset(repo_id, root=root)
    indices = np.linspace(0, len(dataset) - 1, starts).round().astype(int)
    frames = []
    for i in indices:
        item = dataset[int(i)]
        image = (item[image_key] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
        frames.append({"index": int(i), "state": item["observation.state"].numpy(), "image": image})
    return frames


class Client:
    """What LeRobot's ``RobotClient`` sends, over gRPC, for one policy with one camera."""

    def __init__(self, port: int, policy_path: str, image_key: str, image_shape, actions: int):
        import grpc
        from lerobot.async_inference.helpers import RemotePolicyConfig
        from lerobot.transport import services_pb2, services_pb2_grpc
        from lerobot.utils.feature_utils import hw_to_dataset_features

        self.pb = services_pb2
        self.channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        self.stub = services_pb2_grpc.AsyncInferenceStub(self.channel)
        features = hw_to_dataset_features(
            {"x": float, "y": float, CAMERA: tuple(image_shape)}, "observation", use_video=False
        )
        rename = {f"observation.images.{CAMERA}": image_key}
        self.specs = RemotePolicyConfig("sdp", policy_path, features, actions, "cpu", rename_map=rename)
        self.step = 0

    def connect(self) -> None:
        """A new client: ``Ready``, then the policy instructions."""
        self.stub.Ready(self.pb.Empty())
        self.stub.SendPolicyInstructions(self.pb.PolicySetup(data=pickle.dumps(self.specs)))

    def chunk(self, frame: dict, seed: int | None = None) -> torch.Tensor:
        from lerobot.async_inference.helpers import TimedObservation
        from lerobot.transport.utils import send_bytes_in_chunks

        raw = {"x": float(frame["state"][0]), "y": float(frame["state"][1]), CAMERA: frame["image"]}
        obs = TimedObservation(timestamp=time.time(), timestep=self.step, observation=raw, must_go=True)
        self.step += 1
        data = send_bytes_in_chunks(pickle.dumps(obs), self.pb.Observation, silent=True)
        self.stub.SendObservations(data)
        if seed is not None:  # the server samples in its worker thread from torch's global generator
            torch.manual_seed(seed)
        reply = self.stub.GetActions(self.pb.Empty())
        if not reply.data:
            raise RuntimeError("the server sent no actions (its log has the error: 'Error in StreamActions')")
        return torch.stack([a.get_action() for a in pickle.loads(reply.data)])


def _observation(frame: dict, image_key: str) -> dict:
    """``frame`` as a batch of one, as ``lerobot-eval`` hands it to the preprocessor."""
    return {
        "observation.state": torch.as_tensor(frame["state"]).float()[None],
        image_key: torch.as_tensor(frame["image"]).permute(2, 0, 1)[None].float() / 255,
    }


def local_actions(policy, pre, post, frame: dict, image_key: str, seed: int) -> torch.Tensor:
    """``n_action_steps`` actions by ``select_action`` from a fresh history on ``frame``."""
    batch = _observation(frame, image_key)
    policy.reset()
    torch.manual_seed(seed)
    with torch.no_grad():
        return torch.cat(
            [post(policy.select_action(pre(dict(batch)))) for _ in range(policy.config.n_action_steps)]
        )


def check(policy_path: str, repo_id: str, root: str | None, starts: int = 4, chunks: int = 0, fps=10.0):
    """The served chunks against ``select_action``; with ``chunks``, the latencies too."""
    from lerobot.async_inference.configs import PolicyServerConfig
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_sdp import SpikingDiffusionPolicy
    from lerobot_sdp.policy_server import start_server

    policy = SpikingDiffusionPolicy.from_pretrained(policy_path)
    (image_key,) = policy.config.image_features
    pre, post = make_pre_post_processors(policy.config, pretrained_path=policy_path)
    frames = _frames(repo_id, root, starts, image_key)
    n = policy.config.n_action_steps
    config = PolicyServerConfig(host="127.0.0.1", port=_free_port(), fps=int(fps), inference_latency=0.0)
    server, _ = start_server(config)
    client = Client(config.port, policy_path, image_key, frames[0]["image"].shape, n)
    try:
        rows = []
        for k, frame in enumerate(tqdm(frames, desc="served vs select_action")):
            client.connect()
            served = client.chunk(frame, seed=k)
            local = local_actions(policy, pre, post, frame, image_key, seed=k)
            rows.append({"frame": frame["index"], "max_abs_diff": float((served - local).abs().max())})
        result = {"image_key": image_key, "actions_per_chunk": n, "frames": rows}
        result["max_abs_diff"] = max(r["max_abs_diff"] for r in rows)
        if chunks:
            result["latency"] = latency(policy, pre, client, frames[0], image_key, chunks, n / fps)
    finally:
        client.channel.close()
        server.stop(grace=None)
    return result


def latency(policy, pre, client: Client, frame: dict, image_key: str, chunks: int, budget: float) -> dict:
    batch = {k: v for k, v in pre(_observation(frame, image_key)).items() if k.startswith("observation.")}
    alone, served = [], []
    with torch.no_grad():
        for i in tqdm(range(chunks + 2), desc="chunk latency"):
            t0 = time.perf_counter()
            policy.predict_action_chunk_online(batch)  # the server's call: history from the queues
            t1 = time.perf_counter()
            client.chunk(frame)
            t2 = time.perf_counter()
            if i >= 2:  # two warm-up chunks
                alone.append(t1 - t0)
                served.append(t2 - t1)
    return {
        "chunks": chunks,
        "budget_s": budget,
        **{
            f"{name}_{q}_s": percentile(times, int(q[1:]))
            for name, times in (("predict_action_chunk_online", alone), ("served", served))
            for q in ("p50", "p99")
        },
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy.path", dest="policy_path", required=True)
    parser.add_argument("--dataset.repo_id", dest="repo_id", required=True)
    parser.add_argument("--dataset.root", dest="root", default=None)
    parser.add_argument("--starts", type=int, default=8, help="frames, each a new client")
    parser.add_argument("--chunks", type=int, default=50, help="chunks timed (0: no timing)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--fps", type=float, default=10.0, help="control rate (Push-T: 10 Hz)")
    parser.add_argument("--output", type=Path, default=Path("outputs/serve/serve_check.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    result = check(args.policy_path, args.repo_id, args.root, args.starts, args.chunks, args.fps)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    setup = {k: str(v) for k, v in vars(args).items()}
    args.output.write_text(json.dumps({"provenance": provenance(), "setup": setup, **result}, indent=2))
    print(
        f"served against select_action, {len(result['frames'])} frames: max |diff| {result['max_abs_diff']:.3g}"
    )
    if "latency" in result:
        lat = result["latency"]
        print(
            f"chunk latency (budget {lat['budget_s']:.2f} s): predict_action_chunk_online p50 "
            f"{lat['predict_action_chunk_online_p50_s']:.3f} s, p99 {lat['predict_action_chunk_online_p99_s']:.3f} s; "
            f"served p50 {lat['served_p50_s']:.3f} s, p99 {lat['served_p99_s']:.3f} s"
        )
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
