"""Action-chunk latency for control: batch 1, p50 and p99, against the time a chunk's actions last.

    python -m benchmarks.latency                    # writes outputs/latency/latency.json
    python -m benchmarks.latency --chunks 50 --sizes small --samplers DDIM-10 DDIM-6
    python -m benchmarks.latency --sizes small --samplers DDIM-10 --refiner-dims 32 64 128

On an idle machine, in one process: for each U-Net size of ``benchmarks.speed`` and each sampler
(``--samplers``; by default DDPM-100, DDIM-10, DDIM-4, DDIM-2) it generates ``--chunks`` action
chunks (``--ddpm-chunks`` for DDPM) at batch 1 for the ANN and for SDP at T_S in {1, 2, 4}
(``predict_action_chunk``, ``--threads`` torch threads), and reports the median and the 99th
percentile (nearest rank), the ratio of SDP's median to the ANN's, and whether the p99 chunk fits
the control budget ``n_action_steps / fps``: the time the chunk's executed actions last, inside
which the next chunk must be ready (Push-T: 8 / 10 Hz = 0.8 s). Untrained weights: on a CPU the
arithmetic is dense whatever the spikes, so the time does not depend on training.
``--refiner-dims`` adds the hybrid, SDP at T_S = 4 with a LeRobot U-Net of those widths
(``refiner_path``) for the last ``--refiner-steps`` denoising steps; ``--low-noise-snn-timesteps``
adds SDP at T_S = 4 with that T_S at the diffusion timesteps t < 40 (``low_noise_snn_timesteps``).
"""

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import torch
from tqdm import tqdm

from benchmarks.common import provenance
from benchmarks.speed import ACTION, FEATURES, SIZES, make_policy, set_sampler, train_batch

SAMPLERS = ["DDPM-100", "DDIM-10", "DDIM-4", "DDIM-2"]
POLICIES = [("ann", 4), ("sdp", 1), ("sdp", 2), ("sdp", 4)]


def sampler(name: str) -> tuple[str, int]:
    """``"DDIM-6"`` -> ``("DDIM", 6)``: a LeRobot noise scheduler and its number of denoising steps."""
    scheduler, _, steps = name.partition("-")
    if scheduler not in ("DDPM", "DDIM") or not steps.isdigit() or int(steps) < 1:
        raise argparse.ArgumentTypeError(
            f"sampler {name!r}: expected DDPM-<steps> or DDIM-<steps>, e.g. DDIM-10"
        )
    return scheduler, int(steps)


def percentile(values: list[float], q: float) -> float:
    """Nearest-rank percentile: the smallest value with at least q% of the values at or below it."""
    ordered = sorted(values)
    return ordered[max(0, math.ceil(q / 100 * len(ordered)) - 1)]


def chunk_times(policy, scheduler: str, steps: int, chunks: int) -> list[float]:
    """``chunks`` batch-1 chunk latencies in seconds, after two warm-up chunks."""
    set_sampler(policy, scheduler, steps)
    batch = {k: v for k, v in train_batch(1, "cpu").items() if k.startswith("observation.")}
    for _ in range(2):
        policy.predict_action_chunk(batch)
    times = []
    for _ in range(chunks):
        t0 = time.perf_counter()
        policy.predict_action_chunk(batch)
        times.append(time.perf_counter() - t0)
    return times


def make_hybrid(dims, embed, refiner_dims, refiner_steps, folder: Path):
    """SDP at ``dims`` with an untrained LeRobot U-Net at ``refiner_dims``, saved to ``folder``, as
    its refiner for the last ``refiner_steps`` denoising steps."""
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    from lerobot_sdp import SpikingDiffusionConfig, SpikingDiffusionPolicy

    common = dict(input_features=dict(FEATURES), output_features=dict(ACTION), device="cpu")
    common.update(diffusion_step_embed_dim=embed, horizon=16, n_action_steps=8, n_obs_steps=2)
    sdp = SpikingDiffusionConfig(down_dims=dims, **common)
    torch.manual_seed(0)
    DiffusionPolicy(
        DiffusionConfig(
            down_dims=refiner_dims,
            prediction_type=sdp.prediction_type,
            normalization_mapping=dict(sdp.normalization_mapping),
            pretrained_backbone_weights=None,
            **common,
        )
    ).save_pretrained(folder)
    sdp.refiner_path, sdp.refiner_steps = str(folder), refiner_steps
    return SpikingDiffusionPolicy(sdp)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--chunks", type=int, default=50, help="chunks per row of the DDIM samplers")
    parser.add_argument("--ddpm-chunks", type=int, default=20, help="chunks per DDPM-100 row (10x slower)")
    parser.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument(
        "--samplers",
        nargs="+",
        type=sampler,
        default=[sampler(s) for s in SAMPLERS],
        help="DDPM-<k> or DDIM-<k>",
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--fps", type=float, default=10.0, help="control rate (Push-T: 10 Hz)")
    parser.add_argument("--output", type=Path, default=Path("outputs/latency/latency.json"))
    parser.add_argument("--refiner-dims", type=int, nargs="+", default=None, help="add the hybrid rows")
    parser.add_argument("--refiner-steps", type=int, default=2)
    parser.add_argument(
        "--low-noise-snn-timesteps", type=int, default=None, help="add SDP with this T_S at t < 40"
    )
    args = parser.parse_args(argv)
    if min(args.chunks, args.ddpm_chunks) < 1:
        parser.error(f"--chunks and --ddpm-chunks must be >= 1, got {args.chunks} and {args.ddpm_chunks}")
    torch.set_num_threads(args.threads)
    rows = []
    policies = POLICIES + ([("sdp+refiner", 4)] if args.refiner_dims else [])
    policies += [("sdp+low-noise", 4)] if args.low_noise_snn_timesteps else []
    jobs = [(size, kind, ts, s) for size in args.sizes for kind, ts in policies for s in args.samplers]
    jobs = [j for j in jobs if j[1] != "sdp+refiner" or j[3][1] > args.refiner_steps]
    refiner_folder = tempfile.TemporaryDirectory()
    for size, kind, ts, (scheduler, steps) in tqdm(jobs, desc="policies x samplers"):
        dims, embed = SIZES[size]
        if kind == "sdp+refiner":
            folder = Path(refiner_folder.name) / size
            policy = make_hybrid(dims, embed, tuple(args.refiner_dims), args.refiner_steps, folder)
        elif kind == "sdp+low-noise":
            policy = make_policy(
                "sdp", dims, embed, "cpu", low_noise_snn_timesteps=args.low_noise_snn_timesteps
            )
        else:
            policy = make_policy(kind, dims, embed, "cpu", snn_timesteps=ts)
        budget = policy.config.n_action_steps / args.fps
        times = chunk_times(
            policy, scheduler, steps, args.ddpm_chunks if scheduler == "DDPM" else args.chunks
        )
        p50, p99 = percentile(times, 50), percentile(times, 99)
        rows.append(
            {
                "size": size,
                "down_dims": list(dims),
                "policy": kind,
                "snn_timesteps": ts if kind != "ann" else None,
                **(
                    {"refiner": {"down_dims": args.refiner_dims, "steps": args.refiner_steps}}
                    if kind == "sdp+refiner"
                    else {}
                ),
                **(
                    {
                        "low_noise_snn_timesteps": args.low_noise_snn_timesteps,
                        "low_noise_below": policy.config.low_noise_below,
                    }
                    if kind == "sdp+low-noise"
                    else {}
                ),
                "sampler": f"{scheduler}-{steps}",
                "chunks": len(times),
                "p50_s": p50,
                "p99_s": p99,
                "budget_s": budget,
                "fits_budget_p99": p99 <= budget,
            }
        )
    for row in rows:
        ann = next(
            r
            for r in rows
            if r["policy"] == "ann" and (r["size"], r["sampler"]) == (row["size"], row["sampler"])
        )
        row["p50_ratio_to_ann"] = row["p50_s"] / ann["p50_s"]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    setup = {k: str(v) for k, v in vars(args).items()}
    args.output.write_text(json.dumps({"provenance": provenance(), "setup": setup, "rows": rows}, indent=2))
    print(
        f"{'size':<8} {'policy':<9} {'sampler':<9} {'p50 s':>8} {'p99 s':>8} {'x ANN':>6}  fits {budget:.2f} s"
    )
    for r in rows:
        name = {
            "ann": "ANN",
            "sdp+refiner": "SDP T4+R",
            "sdp+low-noise": f"SDP T4/{args.low_noise_snn_timesteps}",
        }
        name = name.get(r["policy"], f"SDP T{r['snn_timesteps']}")
        print(
            f"{r['size']:<8} {name:<9} {r['sampler']:<9} {r['p50_s']:8.3f} {r['p99_s']:8.3f} "
            f"{r['p50_ratio_to_ann']:6.2f}  {'yes' if r['fits_budget_p99'] else 'no'}"
        )
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
