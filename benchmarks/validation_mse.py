"""Validation action MSE along training (the paper's Fig. 8, on Push-T): generated vs held-out actions.

    python -m benchmarks.validation_mse --runs outputs/pusht_cpu_budget/{sdp,sdp_fixed,ann} \\
        --dataset.root ~/data/pusht_keypoints --episodes 196-205 --output outputs/validation_mse

For every checkpoint of every run, the policy generates action chunks for ``--samples`` frames
drawn (with a fixed seed) from the held-out episodes, with its own scheduler and number of
denoising steps. The MSE is taken in the policy's normalized action space ([-1, 1] with the
default MIN_MAX), over the ``n_action_steps`` executed actions, padding excluded. Writes
``validation_mse.json`` and ``validation_mse.png``.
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
def checkpoint_mse(
    model_dir: Path, repo_id: str, root: str, episodes: list[int], samples: int, seed: int
) -> dict:
    """Validation action MSE of one checkpoint (``mse``), the MSE of each executed step
    (``mse_by_step``: the first is the action executed first) and ``jerk_ratio``, the mean squared
    second difference along the executed chunk, generated over recorded (chunks with no padding)."""
    config = PreTrainedConfig.from_pretrained(model_dir)
    policy = get_policy_class(config.type).from_pretrained(model_dir, config=config)
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=str(model_dir))
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    dataset = LeRobotDataset(
        repo_id, root=root, episodes=episodes, delta_timestamps=resolve_delta_timestamps(config, meta)
    )
    g = torch.Generator().manual_seed(seed)
    index = torch.randperm(len(dataset), generator=g)[:samples]
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(dataset, index.tolist()), batch_size=64)
    start, stop = config.n_obs_steps - 1, config.n_obs_steps - 1 + config.n_action_steps
    total, count = 0.0, 0
    by_step, by_step_count = torch.zeros(config.n_action_steps), torch.zeros(config.n_action_steps)
    jerk_generated, jerk_recorded = 0.0, 0.0
    torch.manual_seed(seed)
    for batch in loader:
        batch = preprocessor(batch)
        policy.reset()
        obs = {k: v for k, v in batch.items() if k.startswith("observation.")}
        pred = policy.predict_action_chunk(obs)
        target = batch["action"][:, start:stop]
        valid = ~batch["action_is_pad"][:, start:stop]
        err = ((pred - target) ** 2).mean(-1)
        total += err[valid].sum().item()
        count += valid.sum().item()
        by_step += (err * valid).sum(0)
        by_step_count += valid.sum(0)
        full = valid.all(1)
        jerk_generated += second_difference_energy(pred[full])
        jerk_recorded += second_difference_energy(target[full])
    return {
        "mse": total / count,
        "mse_by_step": (by_step / by_step_count).tolist(),
        "jerk_ratio": jerk_generated / jerk_recorded,
    }


def second_difference_energy(chunks: torch.Tensor) -> float:
    """Sum over chunks of the mean squared second difference along the horizon (dim 1)."""
    d2 = chunks[:, 2:] - 2 * chunks[:, 1:-1] + chunks[:, :-2]
    return (d2**2).sum(-1).mean(-1).sum().item()


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", nargs="*", type=Path, default=[], help="lerobot-train output dirs")
    parser.add_argument("--dataset.repo_id", dest="repo_id", default="local/pusht_keypoints")
    parser.add_argument("--dataset.root", dest="root", required=True)
    parser.add_argument("--episodes", default=HELD_OUT_EPISODES, help="held-out episodes, e.g. 196-205")
    parser.add_argument("--samples", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=Path("outputs/validation_mse"))
    parser.add_argument(
        "--steps", type=int, nargs="*", help="score only these checkpoint steps (default: all)"
    )
    parser.add_argument(
        "--details",
        action="store_true",
        help="also the MSE of each executed step and the jerk ratio (generated / recorded)",
    )
    parser.add_argument(
        "--keep",
        nargs="*",
        default=[],
        help="run names whose curves to keep from --output's validation_mse.json instead of recomputing",
    )
    args = parser.parse_args()
    if not args.runs and not args.keep:
        parser.error("name --runs to score, --keep curves to redraw, or both")
    episodes = parse_episodes(args.episodes)
    results = {}
    if args.keep:
        previous = json.loads((args.output / "validation_mse.json").read_text())
        if (previous["episodes"], previous["samples"]) != (args.episodes, args.samples):
            raise SystemExit(f"--keep: {args.output / 'validation_mse.json'} used other episodes or samples")
        results = {name: previous["curves"][name] for name in args.keep}
    for run in args.runs:
        curve = []
        for ckpt in sorted((run / "checkpoints").iterdir()):
            if not ckpt.name.isdigit() or (args.steps and int(ckpt.name) not in args.steps):
                continue
            scores = checkpoint_mse(
                ckpt / "pretrained_model", args.repo_id, args.root, episodes, args.samples, args.seed
            )
            scores = scores if args.details else {"mse": scores["mse"]}
            curve.append({"step": int(ckpt.name), **scores})
            extra = (
                f", first action {scores['mse_by_step'][0]:.4f}, jerk {scores['jerk_ratio']:.1f}x the recorded"
                if args.details
                else ""
            )
            print(
                f"{run.name} step {int(ckpt.name)}: validation action MSE {scores['mse']:.4f}{extra}",
                flush=True,
            )
        results[run.name] = curve
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "validation_mse.json").write_text(
        json.dumps(
            {
                "provenance": provenance(),
                "episodes": args.episodes,
                "samples": args.samples,
                "curves": results,
            },
            indent=2,
        )
    )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    colors = plt.cm.tab20.colors  # one colour per run up to 20, where the default cycle repeats after 10
    for i, (name, curve) in enumerate(results.items()):
        ax.plot(
            [c["step"] for c in curve],
            [c["mse"] for c in curve],
            marker="o",
            label=name,
            color=colors[i % len(colors)],
        )
    ax.set_xlabel("training step")
    ax.set_ylabel("validation action MSE (normalized)")
    ax.set_title(f"Push-T held-out episodes {args.episodes}")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.tight_layout()
    fig.savefig(args.output / "validation_mse.png", dpi=120)
    print(f"wrote {args.output / 'validation_mse.json'} and validation_mse.png")


if __name__ == "__main__":
    main()
