"""Where along the diffusion chain SDP loses to the ANN: held-out denoising loss per diffusion step.

    python -m benchmarks.research.loss_by_timestep --runs ~/runs/{sdp,ann} --dataset.root ~/data/pusht_keypoints

For each run's last checkpoint, every frame of the held-out episodes is noised to each of
``--timesteps`` (same noise for every run) and denoised once; the loss is the policy's own
training target (the clean action for sample prediction, the noise for epsilon), MSE in the
normalized action space over the whole horizon. A large gap at high diffusion steps means the
network maps observations to actions worse; one at low steps, that it carries the noisy input
through less precisely. Writes ``loss_by_timestep.json`` and ``loss_by_timestep.png``.
"""

import argparse
import json
from pathlib import Path

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

import lerobot_sdp  # noqa: F401  (registers "sdp")
from benchmarks.common import HELD_OUT_EPISODES, parse_episodes, provenance


@torch.no_grad()
def loss_by_timestep(
    model_dir: Path, repo_id: str, root: str, episodes: list[int], timesteps: list[int], seed: int
) -> dict[int, float]:
    config = PreTrainedConfig.from_pretrained(model_dir)
    policy = get_policy_class(config.type).from_pretrained(model_dir, config=config)
    policy.eval()
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=str(model_dir))
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    dataset = LeRobotDataset(
        repo_id, root=root, episodes=episodes, delta_timestamps=resolve_delta_timestamps(config, meta)
    )
    loader = torch.utils.data.DataLoader(dataset, batch_size=256)
    model = policy.diffusion
    totals, count = dict.fromkeys(timesteps, 0.0), 0
    g = torch.Generator().manual_seed(seed)
    for batch in loader:
        batch = preprocessor(batch)
        cond = model._prepare_global_conditioning(batch)
        action = batch["action"]
        noise = torch.randn(action.shape, generator=g)
        target = action if config.prediction_type == "sample" else noise
        for t in timesteps:
            steps = torch.full((len(action),), t, dtype=torch.long)
            pred = model.unet(model.noise_scheduler.add_noise(action, noise, steps), steps, global_cond=cond)
            totals[t] += ((pred - target) ** 2).mean().item() * len(action)
        count += len(action)
    return {t: totals[t] / count for t in timesteps}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", nargs="+", type=Path, required=True, help="lerobot-train output dirs")
    parser.add_argument("--dataset.repo_id", dest="repo_id", default="local/pusht_keypoints")
    parser.add_argument("--dataset.root", dest="root", required=True)
    parser.add_argument("--episodes", default=HELD_OUT_EPISODES, help="held-out episodes, first-last")
    parser.add_argument("--timesteps", type=int, nargs="+", default=[0, 5, 10, 20, 40, 60, 80, 99])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=Path("outputs/loss_by_timestep"))
    args = parser.parse_args()
    episodes = parse_episodes(args.episodes)
    for run in args.runs:
        if not (run / "checkpoints" / "last" / "pretrained_model").is_dir():
            parser.error(
                f"{run} has no checkpoints/last/pretrained_model (is it a lerobot-train output dir?)"
            )

    curves = {}
    for run in args.runs:
        curves[run.name] = loss_by_timestep(
            run / "checkpoints" / "last" / "pretrained_model",
            args.repo_id,
            args.root,
            episodes,
            args.timesteps,
            args.seed,
        )
        print(run.name, " ".join(f"t={t}: {v:.4f}" for t, v in curves[run.name].items()), flush=True)
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "loss_by_timestep.json").write_text(
        json.dumps(
            {
                "provenance": provenance(),
                "episodes": args.episodes,
                "seed": args.seed,
                "runs": {k: str(r) for k, r in zip(curves, args.runs, strict=True)},
                "curves": {k: {str(t): v for t, v in c.items()} for k, c in curves.items()},
            },
            indent=2,
        )
    )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, c in curves.items():
        ax.plot(list(c), list(c.values()), marker="o", label=name)
    ax.set_xlabel("diffusion step t (0: least noise)")
    ax.set_ylabel("held-out denoising loss (MSE)")
    ax.set_yscale("log")
    ax.set_title(f"Held-out episodes {args.episodes}, last checkpoints, one denoiser pass", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.output / "loss_by_timestep.png", dpi=120)
    print(f"wrote {args.output / 'loss_by_timestep.json'} and loss_by_timestep.png")


if __name__ == "__main__":
    main()
