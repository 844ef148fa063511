"""Screen a hybrid sampler: SDP for the early denoising steps, a small float U-Net for the last ones.

    python -m benchmarks.research.hybrid_screen benchmarks/results/steps_frontier/hybrid.json \\
        --sdp outputs/train_with_teacher/sdp/checkpoints/last/pretrained_model \\
        --refiner "ANN (16,32,64)=outputs/steps_frontier/ann16/checkpoints/last/pretrained_model" \\
        --refiner-below 10 20 --dataset.root outputs/data/pusht_keypoints --env-seeds 1000 2000 3000

A screen before the sampler is built into the policy: each point runs
``benchmarks.research.denoiser_swap_eval`` (``lerobot-eval`` of the SDP checkpoint with DDIM-10,
the refiner's U-Net at every diffusion step t < ``--refiner-below``; DDIM-10 visits t = 90, 80,
..., 0, so T = 10 hands it the last step and T = 20 the last two). The refiner must be trained on
the same data with the same normalization, as the recipes' ANNs are. A chunk is priced as
(10 - k) SDP steps at the firing rates ``benchmarks.steps_frontier`` measures with DDIM-10, plus
k refiner steps, plus both condition passes, at fp32 and int8.
"""

import argparse
import json
import sys
from pathlib import Path

from benchmarks import frontier
from benchmarks.common import provenance
from benchmarks.steps_frontier import price

STEPS = 10


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("record", type=Path, help="the JSON to write (resumed when it exists)")
    parser.add_argument("--sdp", type=Path, required=True, help="the SDP checkpoint")
    parser.add_argument("--refiner", action="append", required=True, help="NAME=FOLDER of an ANN; repeat")
    parser.add_argument("--refiner-below", type=int, nargs="+", default=[10, 20])
    parser.add_argument("--dataset.repo_id", dest="repo_id", default="local/pusht_keypoints")
    parser.add_argument("--dataset.root", dest="root", required=True)
    parser.add_argument("--env-seeds", type=int, nargs="+", default=[1000, 2000, 3000])
    parser.add_argument("--episodes", type=int, default=100)
    args = parser.parse_args(argv)
    record = json.loads(args.record.read_text()) if args.record.is_file() else {"points": []}
    record.setdefault("provenance", provenance())
    args.record.parent.mkdir(parents=True, exist_ok=True)
    # refiner_steps=0: a hybrid checkpoint is screened as SDP alone plus the refiner named here
    sdp = price(args.sdp, STEPS, args.repo_id, args.root, frontier.ENERGY_SAMPLES, refiner_steps=0)
    for spec in args.refiner:
        name, _, path = spec.partition("=")
        ann = price(Path(path), STEPS, args.repo_id, args.root, frontier.ENERGY_SAMPLES)
        for below in args.refiner_below:
            k = below // (100 // STEPS)
            label = f"SDP + {name} for the last {k}"
            point = next((p for p in record["points"] if p["name"] == label), None)
            if point is None:
                sdp_part = frontier.chunk_energy(
                    sdp["sops_per_step"], sdp["float_macs_per_step"], 0, STEPS - k
                )
                ann_part = frontier.chunk_energy(0, ann["float_macs_per_step"], 0, k)
                conditions = frontier.chunk_energy(
                    0, 0, sdp["condition_macs_per_chunk"] + ann["condition_macs_per_chunk"]
                )
                energy = {p: sdp_part[p] + ann_part[p] + conditions[p] for p in frontier.PRICING}
                point = {"name": label, "sdp": str(args.sdp), "refiner": path, "refiner_steps": k}
                point.update(family="SDP + float refiner", energy_uJ_per_chunk=energy, closed_loop={})
                point["provenance"] = provenance()  # a record may gather points of several commands
                record["points"].append(point)
            for env_seed in args.env_seeds:
                if str(env_seed) in point["closed_loop"]:
                    continue
                out = args.record.parent / args.record.stem / label.replace(" ", "_") / f"seed{env_seed}"
                swap = [sys.executable, "-m", "benchmarks.research.denoiser_swap_eval", "--ann", path]
                swap += ["--ann-below", str(below), "--"]
                point["closed_loop"][str(env_seed)] = frontier.lerobot_eval(
                    args.sdp,
                    STEPS,
                    env_seed,
                    args.episodes,
                    out,
                    tool=swap,
                    flags=("--policy.refiner_steps=0",),
                )
                print(f"{label}: env seed {env_seed}: {point['closed_loop'][str(env_seed)]}", flush=True)
                args.record.write_text(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
