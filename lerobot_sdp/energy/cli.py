"""``lerobot-sdp-energy``: measure an SDP checkpoint's firing rates on dataset frames and price them.

    lerobot-sdp-energy --policy.path=outputs/train/sdp/checkpoints/last/pretrained_model \\
        --dataset.repo_id=local/pusht_keypoints --dataset.root=~/data/pusht_keypoints --n-batches 2

Prints the per-layer table and writes ``energy.json`` (with the command, commit and machine that
made it), ``firing_rates.png``, ``thresholds.png`` and ``energy.png`` to ``--output-dir``.
"""

import argparse
import json
from pathlib import Path

import torch
from torch import Tensor

from lerobot_sdp.energy.figures import save_figures
from lerobot_sdp.energy.report import ENERGY_PRESETS_PJ, measure_energy
from lerobot_sdp.provenance import provenance


def load_batches(
    policy, preprocessor, repo_id: str, root: str | None, n_batches: int, batch_size: int, seed: int = 0
):
    """``n_batches`` of normalized dataset observations, in LeRobot's layout for the policy."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    delta = resolve_delta_timestamps(policy.config, meta)
    dataset = LeRobotDataset(repo_id, root=root, delta_timestamps=delta)
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=True, generator=torch.Generator().manual_seed(seed)
    )
    batches = []
    for batch in loader:
        batch = preprocessor(batch)
        batches.append(
            {k: v for k, v in batch.items() if k.startswith("observation.") and isinstance(v, Tensor)}
        )
        if len(batches) == n_batches:
            break
    return batches


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="lerobot-sdp-energy", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--policy.path", dest="policy_path", required=True, help="SDP checkpoint dir or Hub repo id"
    )
    parser.add_argument("--dataset.repo_id", dest="repo_id", required=True)
    parser.add_argument("--dataset.root", dest="root", default=None)
    parser.add_argument("--n-batches", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument(
        "--num-inference-steps",
        type=int,
        default=None,
        help="denoising steps per chunk (default: the checkpoint's)",
    )
    parser.add_argument("--preset", default="fp32-45nm", choices=sorted(ENERGY_PRESETS_PJ))
    parser.add_argument("--e-ac-pj", type=float, default=None, help="override E_AC (pJ per accumulate)")
    parser.add_argument(
        "--e-mac-pj", type=float, default=None, help="override E_MAC (pJ per multiply-accumulate)"
    )
    parser.add_argument("--output-dir", type=Path, default=Path("outputs/energy"))
    parser.add_argument("--seed", type=int, default=0, help="seeds the frames drawn and the diffusion noise")
    args = parser.parse_args(argv)
    for name in ("n_batches", "batch_size", "num_inference_steps"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    for name in ("e_ac_pj", "e_mac_pj"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            parser.error(f"--{name.replace('_', '-')} (pJ per operation) must be > 0, got {value}")

    from lerobot.policies.factory import make_pre_post_processors

    import lerobot_sdp  # noqa: F401  (registers "sdp")
    from lerobot_sdp.modeling_sdp import SpikingDiffusionPolicy

    policy = SpikingDiffusionPolicy.from_pretrained(args.policy_path)
    if args.num_inference_steps is not None:
        policy.diffusion.num_inference_steps = args.num_inference_steps
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=args.policy_path)
    batches = load_batches(
        policy, preprocessor, args.repo_id, args.root, args.n_batches, args.batch_size, args.seed
    )
    torch.manual_seed(args.seed)  # the sampling noise sets the firing rates: same seed, same report
    report = measure_energy(policy, batches, args.preset, args.e_ac_pj, args.e_mac_pj)
    print(report.table())
    args.output_dir.mkdir(parents=True, exist_ok=True)
    result = {
        "provenance": provenance("lerobot-sdp-energy", argv),
        "policy_path": str(args.policy_path),
        "dataset": args.repo_id,
        **report.to_dict(),
    }
    (args.output_dir / "energy.json").write_text(json.dumps(result, indent=2))
    figures = save_figures(report, args.output_dir)
    print(f"wrote {args.output_dir / 'energy.json'} and {', '.join(str(p) for p in figures)}")


if __name__ == "__main__":
    main()
