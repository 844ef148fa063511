"""The fused LIF against the plain one in SDP's training step, layer by layer and whole.

    python -m benchmarks.research.profile_lif_training [--size default|small] [--repeats 5] \\
        [--output benchmarks/results/speed/lif_training.json]

1. Every LIF layer alone, forward + backward at the input shape it gets in a batch-64 training
   step (T_S = 4): the fused autograd function against the plain per-step loop, median of
   ``--repeats`` calls, each measured in three alternating rounds (the best round kept).
2. The whole training step (forward, backward, Adam) with each, in alternation
   (``benchmarks.speed.interleaved_train_steps``).
"""

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from benchmarks.common import provenance
from benchmarks.speed import (
    SIZES,
    interleaved_train_steps,
    make_policy,
    set_lif_fused,
    train_batch,
    train_step_fn,
)
from lerobot_sdp.spiking import LIFNode
from lerobot_sdp.spiking.lif import FusedLIFFunction, lif_multistep_reference


def lif_call(layer: LIFNode, x: torch.Tensor, fused: bool) -> float:
    x = x.clone().requires_grad_(True)
    theta = layer.threshold.detach().clone().requires_grad_(True)
    t0 = time.perf_counter()
    if fused:
        spikes = FusedLIFFunction.apply(x, theta, layer.tau, layer.surrogate)
    else:
        spikes = lif_multistep_reference(x, theta, layer.tau, layer.surrogate)
    spikes.backward(torch.ones_like(spikes))
    return time.perf_counter() - t0


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", default="default", choices=sorted(SIZES))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--output", type=Path)
    args = parser.parse_args()
    dims, embed = SIZES[args.size]
    policy = make_policy("sdp", dims, embed, "cpu", 4)
    batch = train_batch(64, "cpu")
    inputs = []
    hooks = [
        m.register_forward_pre_hook(lambda m, a: inputs.append((m, a[0].detach().float())))
        for m in policy.modules()
        if isinstance(m, LIFNode)
    ]
    policy.train()
    policy.forward(batch)  # the real currents of one step, shapes and values
    for h in hooks:
        h.remove()
    layers = []
    for layer, x in inputs:
        best = {}
        for _ in range(3):
            for fused in (True, False):
                t = statistics.median(lif_call(layer, x, fused) for _ in range(args.repeats))
                best[fused] = min(best.get(fused, t), t)
        layers.append({"shape": list(x.shape), "fused_s": best[True], "plain_s": best[False]})
        print(
            f"{str(tuple(x.shape)):<22} fused {best[True] * 1e3:7.2f} ms   plain {best[False] * 1e3:7.2f} ms"
        )
    fused_total, plain_total = (sum(r[k] for r in layers) for k in ("fused_s", "plain_s"))
    print(f"all LIF layers: fused {fused_total:.3f} s, plain {plain_total:.3f} s")
    plain = make_policy("sdp", dims, embed, "cpu", 4)
    set_lif_fused(plain, False)
    steps = {True: train_step_fn(policy, batch), False: train_step_fn(plain, batch)}
    medians = interleaved_train_steps(steps, args.repeats, 1, "cpu")
    step_fused, step_plain = medians[True], medians[False]
    print(f"training step, in alternation: fused {step_fused:.3f} s, plain {step_plain:.3f} s")
    if args.output:
        record = {
            "provenance": provenance(),
            "size": args.size,
            "down_dims": list(dims),
            "torch_threads": torch.get_num_threads(),
            "layers": layers,
            "lif_layers_fused_s": fused_total,
            "lif_layers_plain_s": plain_total,
            "train_step_fused_lif_s": step_fused,
            "train_step_plain_lif_s": step_plain,
        }
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(record, indent=2))
        print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
