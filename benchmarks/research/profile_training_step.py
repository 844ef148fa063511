"""Where a training step's CPU time goes, SDP against the ANN, by torch.profiler.

    python -m benchmarks.research.profile_training_step [--size default|small] [--steps 3] \\
        [--output benchmarks/results/speed/profile_small.json]

Profiles ``--steps`` batch-64 training steps (forward, backward, Adam) of the ANN and of SDP at
T_S = 4 after two warm-up steps, and prints each one's top operators by self CPU time, with the
share of the step each takes. An idle machine; 2 torch threads unless ``--threads``.
"""

import argparse
import json
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from benchmarks.common import provenance
from benchmarks.speed import SIZES, make_policy, train_batch, train_step_fn


def profile_steps(kind: str, size: str, steps: int, top: int) -> dict:
    dims, embed = SIZES[size]
    policy = make_policy(kind, dims, embed, "cpu", 4)
    step = train_step_fn(policy, train_batch(64, "cpu"))
    for _ in range(2):
        step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            step()
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    rows = sorted(events, key=lambda e: -e.self_cpu_time_total)[:top]
    return {
        "policy": kind,
        "size": size,
        "step_ms": total / steps / 1e3,
        "top": [
            {
                "op": e.key,
                "ms_per_step": e.self_cpu_time_total / steps / 1e3,
                "share": e.self_cpu_time_total / total,
                "calls_per_step": e.count / steps,
            }
            for e in rows
        ],
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", default="small", choices=sorted(SIZES))
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--top", type=int, default=15)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--output", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    results = []
    for kind in ("ann", "sdp"):
        result = profile_steps(kind, args.size, args.steps, args.top)
        results.append(result)
        print(f"\n{kind} at {args.size}: {result['step_ms']:.1f} ms of operator time per step")
        for row in result["top"]:
            print(
                f"  {row['ms_per_step']:8.1f} ms {100 * row['share']:5.1f}%  {row['calls_per_step']:6.0f} calls  {row['op']}"
            )
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps({"provenance": provenance(), "results": results}, indent=2))


if __name__ == "__main__":
    main()
