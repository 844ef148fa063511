"""SDP vs LeRobot's Diffusion Policy: training-step time, action-chunk latency, memory, in one process.

    python -m benchmarks.speed                      # full table, writes outputs/speed/speed.json
    python -m benchmarks.speed --quick              # small size, fewer repeats (a smoke run)
    python -m benchmarks.speed --sizes default --timesteps 4   # one size, SDP at T_S = 4 only

For each U-Net size (the Push-T default (256, 512, 1024) and (64, 128, 256)) it times, on the
same machine and in the same process, with medians over repeats:

* the training step at batch 64: forward + backward + Adam step, every variant of a size in
  turn, round after round (so that drift in the machine's speed falls on all alike);
* the action chunk at batch 1: ``predict_action_chunk`` with DDPM-100 and DDIM-10;
* memory: tensors autograd saves for backward in one training step (CPU), and peak CUDA memory;
  and the same with ``gradient_checkpointing`` for the ANN and SDP at T_S = 4 (``--memory-only``
  measures just that, with no timings, so it may run while the machine is busy);

for the ANN, for SDP at T_S in {1, 2, 4, 8}, and for SDP at T_S = 4 without its three levers
(policy ``sdp_no_levers``: ``threshold_stagger=0``, ``norm_over_time=False``,
``condition_skip=False``), and reports ratios to the ANN. It also times, in the same rounds,
SDP at T_S = 4 with the plain (unfused, per-step autograd) LIF and LeRobot's ANN with SDP's
``Conv1d`` (``ann_weight_grad_gemm``: the weight-gradient GEMM alone), and the cost of the
spiking diagnostics that ``forward`` returns for ``lerobot-train``'s log. Runs on CUDA too
when present.
"""

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

from benchmarks.common import provenance
from lerobot_sdp import SpikingDiffusionConfig, SpikingDiffusionPolicy
from lerobot_sdp.spiking import LIFNode
from lerobot_sdp.spiking_unet import Conv1d

FEATURES = {
    "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
    "observation.environment_state": PolicyFeature(FeatureType.ENV, (16,)),
}
ACTION = {"action": PolicyFeature(FeatureType.ACTION, (2,))}
SIZES = {"default": ((256, 512, 1024), 256), "small": ((64, 128, 256), 128)}
NO_LEVERS = {"threshold_stagger": 0.0, "norm_over_time": False, "condition_skip": False}


def make_policy(kind: str, dims, embed, device, snn_timesteps=4, gradient_checkpointing=False, **sdp_fields):
    common = dict(
        input_features=dict(FEATURES),
        output_features=dict(ACTION),
        device=device,
        down_dims=dims,
        diffusion_step_embed_dim=embed,
        horizon=16,
        n_action_steps=8,
        n_obs_steps=2,
        gradient_checkpointing=gradient_checkpointing,
    )
    torch.manual_seed(0)
    if kind == "ann":
        policy = DiffusionPolicy(DiffusionConfig(pretrained_backbone_weights=None, **common))
    else:
        levers = NO_LEVERS if kind == "sdp_no_levers" else {}
        policy = SpikingDiffusionPolicy(
            SpikingDiffusionConfig(snn_timesteps=snn_timesteps, **levers, **sdp_fields, **common)
        )
    return policy.to(device)


def train_batch(batch_size, device):
    g = torch.Generator().manual_seed(0)
    batch = {
        "observation.state": torch.rand(batch_size, 2, 2, generator=g) * 2 - 1,
        "observation.environment_state": torch.rand(batch_size, 2, 16, generator=g) * 2 - 1,
        "action": torch.rand(batch_size, 16, 2, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(batch_size, 16, dtype=torch.bool),
    }
    return {k: v.to(device) for k, v in batch.items()}


def sync(device):
    if device == "cuda":
        torch.cuda.synchronize()


def median_time(fn, repeats, warmup, device):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def train_step_fn(policy, batch, forward=None):
    """One training step (forward, backward, Adam) of ``policy`` on ``batch``, as a closure."""
    policy.train()
    opt = torch.optim.Adam(policy.parameters(), lr=1e-4)
    forward = forward or policy.forward

    def step():
        loss, _ = forward(batch)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    return step


def time_train_step(policy, batch, repeats, warmup, device, forward=None):
    return median_time(train_step_fn(policy, batch, forward), repeats, warmup, device)


def saved_activation_mb(policy, batch):
    """Bytes autograd saves for backward in one training forward (CPU memory proxy)."""
    policy.train()
    seen, total = set(), 0

    def pack(t):
        nonlocal total
        key = (t.untyped_storage().data_ptr(), t.untyped_storage().nbytes())
        if key not in seen:
            seen.add(key)
            total += key[1]
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss, _ = policy.forward(batch)
    loss.backward()
    policy.zero_grad(set_to_none=True)
    return total / 2**20


def set_sampler(policy, scheduler: str, steps: int) -> None:
    """Sample with ``scheduler`` ("DDPM" / "DDIM") in ``steps`` denoising steps, in eval mode."""
    from lerobot.policies.diffusion.modeling_diffusion import _make_noise_scheduler

    cfg = policy.config
    policy.diffusion.noise_scheduler = _make_noise_scheduler(
        scheduler,
        num_train_timesteps=cfg.num_train_timesteps,
        beta_start=cfg.beta_start,
        beta_end=cfg.beta_end,
        beta_schedule=cfg.beta_schedule,
        clip_sample=cfg.clip_sample,
        clip_sample_range=cfg.clip_sample_range,
        prediction_type=cfg.prediction_type,
    )
    policy.diffusion.num_inference_steps = steps
    policy.eval()


def time_chunk(policy, scheduler, steps, repeats, warmup, device):
    set_sampler(policy, scheduler, steps)
    batch = {k: v[:1] for k, v in train_batch(1, device).items() if k.startswith("observation.")}
    return median_time(lambda: policy.predict_action_chunk(batch), repeats, warmup, device)


def set_lif_fused(policy, fused: bool):
    for m in policy.modules():
        if isinstance(m, LIFNode):
            m.fused = fused


def forward_without_diagnostics(policy):
    """The plain DiffusionPolicy loss with LIF rate recording off: what diagnostics cost is the difference."""

    def forward(batch):
        for m in policy.modules():
            if isinstance(m, LIFNode):
                m.training = False
        return DiffusionPolicy.forward(policy, batch)

    return forward


def with_weight_grad_gemm(ann):
    """LeRobot's ANN with SDP's ``Conv1d`` in place of ``nn.Conv1d``: the same weights, and the same
    weight-gradient GEMM at the wide, short levels, so that what that change alone buys shows."""
    for module in ann.modules():
        if type(module) is torch.nn.Conv1d:
            module.__class__ = Conv1d
    return ann


def interleaved_train_steps(steps: dict, repeats: int, warmup: int, device) -> dict:
    """Median training step of each closure in ``steps``, taken round-robin (one step of each,
    ``repeats`` rounds), so that drift in the machine's speed falls on all of them alike."""
    for _ in range(warmup):
        for step in steps.values():
            step()
    times = {name: [] for name in steps}
    for _ in range(repeats):
        for name, step in steps.items():
            times[name].append(median_time(step, 1, 0, device))
    return {name: statistics.median(t) for name, t in times.items()}


def run(device, sizes, timesteps, repeats, ddpm_repeats, batch_size):
    rows = []
    for size in sizes:
        dims, embed = SIZES[size]
        batch = train_batch(batch_size, device)
        variants = [("ann", None)] + [("sdp", ts) for ts in timesteps] + [("sdp_no_levers", 4)]
        policies = {(kind, ts): make_policy(kind, dims, embed, device, ts or 4) for kind, ts in variants}
        policies[("ann_weight_grad_gemm", None)] = with_weight_grad_gemm(
            make_policy("ann", dims, embed, device)
        )
        steps = {key: train_step_fn(policy, batch) for key, policy in policies.items()}
        if ("sdp", 4) in policies:
            plain = make_policy("sdp", dims, embed, device, 4)
            set_lif_fused(plain, False)
            steps[("sdp_plain_lif", 4)] = train_step_fn(plain, batch)
        train = interleaved_train_steps(steps, repeats, 2, device)
        for (kind, ts), policy in policies.items():
            row = {
                "device": device,
                "size": size,
                "down_dims": list(dims),
                "policy": kind,
                "snn_timesteps": ts,
                "train_step_s": train[(kind, ts)],
            }
            if device == "cuda":
                torch.cuda.reset_peak_memory_stats()
                time_train_step(policy, batch, 1, 0, device)
                row["cuda_peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
            row["saved_activations_mb"] = saved_activation_mb(policy, batch)
            row["chunk_ddim10_s"] = time_chunk(policy, "DDIM", 10, repeats, 1, device)
            row["chunk_ddpm100_s"] = time_chunk(policy, "DDPM", 100, ddpm_repeats, 1, device)
            if kind == "sdp" and ts == 4:
                row["train_step_no_diagnostics_s"] = time_train_step(
                    policy, batch, repeats, 1, device, forward_without_diagnostics(policy)
                )
                row["train_step_fused_lif_s"] = train[("sdp", 4)]
                row["train_step_plain_lif_s"] = train[("sdp_plain_lif", 4)]
                set_lif_fused(policy, False)
                row["chunk_ddim10_plain_lif_s"] = time_chunk(policy, "DDIM", 10, repeats, 1, device)
                set_lif_fused(policy, True)
            rows.append(row)
            print(json.dumps(row), flush=True)
        del policies, steps
    ann = {(r["device"], r["size"]): r for r in rows if r["policy"] == "ann"}
    for r in rows:
        base = ann[(r["device"], r["size"])]
        for key in ("train_step_s", "chunk_ddim10_s", "chunk_ddpm100_s", "saved_activations_mb"):
            r[f"{key}_vs_ann"] = r[key] / base[key]
    return rows


def checkpointing_memory(device, sizes, batch_size) -> list[dict]:
    """Saved activations of one training step without and with ``gradient_checkpointing``
    (ANN and SDP at T_S = 4): a count of bytes, not a timing, so it needs no idle machine."""
    rows = []
    for size in sizes:
        dims, embed = SIZES[size]
        batch = train_batch(batch_size, device)
        for kind in ("ann", "sdp"):
            row = {"device": device, "size": size, "policy": kind}
            for gc in (False, True):
                policy = make_policy(kind, dims, embed, device, 4, gradient_checkpointing=gc)
                row["saved_activations_gc_mb" if gc else "saved_activations_mb"] = saved_activation_mb(
                    policy, batch
                )
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def table(rows) -> str:
    head = (
        f"{'device':<6} {'size':<8} {'policy':<22} {'T_S':>3} {'train s':>8} {'x ANN':>6} {'DDIM-10 s':>10} "
        f"{'x ANN':>6} {'DDPM-100 s':>10} {'x ANN':>6} {'saved MB':>9}"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"{r['device']:<6} {r['size']:<8} {r['policy']:<22} {r['snn_timesteps'] or '-':>3} "
            f"{r['train_step_s']:8.3f} {r['train_step_s_vs_ann']:6.2f} {r['chunk_ddim10_s']:10.4f} "
            f"{r['chunk_ddim10_s_vs_ann']:6.2f} {r['chunk_ddpm100_s']:10.3f} {r['chunk_ddpm100_s_vs_ann']:6.2f} "
            f"{r['saved_activations_mb']:9.1f}"
        )
    for r in rows:
        if "train_step_plain_lif_s" in r:
            lines.append(
                f"{r['device']} {r['size']} T_S=4: plain LIF train {r['train_step_plain_lif_s']:.3f} s "
                f"(fused {r['train_step_fused_lif_s']:.3f} s, in alternation), plain LIF DDIM-10 {r['chunk_ddim10_plain_lif_s']:.4f} s "
                f"(fused {r['chunk_ddim10_s']:.4f} s); diagnostics cost "
                f"{100 * (r['train_step_s'] / r['train_step_no_diagnostics_s'] - 1):+.1f}% of a training step"
            )
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small size, T_S in {1, 4}, 3 repeats")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--ddpm-repeats", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--timesteps", type=int, nargs="+", default=[1, 2, 4, 8], help="SDP's T_S values")
    parser.add_argument(
        "--memory-only",
        action="store_true",
        help="only the gradient_checkpointing memory table (no timings: safe on a busy machine)",
    )
    parser.add_argument("--output", type=Path, default=Path("outputs/speed/speed.json"))
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    sizes, timesteps, repeats = (
        (["small"], [1, 4], 3) if args.quick else (args.sizes, args.timesteps, args.repeats)
    )
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    rows, memory = [], []
    for device in devices:
        if not args.memory_only:
            rows += run(device, sizes, timesteps, repeats, min(args.ddpm_repeats, repeats), args.batch_size)
        memory += checkpointing_memory(device, sizes, args.batch_size)
    for r in memory:
        print(
            f"{r['device']} {r['size']} {r['policy']}: saved activations {r['saved_activations_mb']:.1f} MB, "
            f"with gradient_checkpointing {r['saved_activations_gc_mb']:.1f} MB "
            f"({100 * (1 - r['saved_activations_gc_mb'] / r['saved_activations_mb']):.0f}% less)"
        )
    if args.memory_only:
        args.output = args.output.with_name(args.output.stem + "_memory.json")
    if rows:
        print(table(rows))
    args.output.parent.mkdir(parents=True, exist_ok=True)
    record = {"provenance": provenance(), "rows": rows, "gradient_checkpointing": memory}
    args.output.write_text(json.dumps(record, indent=2))
    print(f"machine: {record['provenance']['machine']}\nwrote {args.output}")


if __name__ == "__main__":
    main()
