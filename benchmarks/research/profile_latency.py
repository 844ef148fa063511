"""Where the batch-1 denoising step goes: torch profiler of one U-Net call, SDP (T_S = 4) vs the ANN.

    python -m benchmarks.research.profile_latency [--size default|small] [--calls 20]

Prints, per policy, the median wall time of one U-Net call and the self-CPU share of the top
operators, grouped into convolutions, GroupNorm, the LIF update (add/ge/addcmul) and the rest.
"""

import argparse
import statistics
import time

import torch
from torch.profiler import profile

from benchmarks.speed import SIZES, make_policy

GROUPS = {  # operator-name predicates
    "conv": lambda k: "conv" in k,
    "group_norm": lambda k: "group_norm" in k,
    "lif (add/ge/addcmul)": lambda k: k in ("aten::add", "aten::ge", "aten::addcmul"),
    "linear (addmm)": lambda k: k == "aten::addmm",
}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--size", default="default", choices=sorted(SIZES))
    parser.add_argument("--calls", type=int, default=20)
    args = parser.parse_args()
    dims, embed = SIZES[args.size]
    for kind in ("ann", "sdp"):
        policy = make_policy(kind, dims, embed, "cpu").eval()
        unet = policy.diffusion.unet
        x, t, cond = torch.randn(1, 16, 2), torch.tensor([10]), torch.randn(1, 36)
        with torch.no_grad():
            for _ in range(5):
                unet(x, t, cond)
            times = []
            for _ in range(args.calls):
                t0 = time.perf_counter()
                unet(x, t, cond)
                times.append(time.perf_counter() - t0)
            with profile() as prof:
                for _ in range(args.calls):
                    unet(x, t, cond)
        events = prof.key_averages()
        total = sum(e.self_cpu_time_total for e in events)
        shares = dict.fromkeys(GROUPS, 0.0)
        for e in events:
            for g, matches in GROUPS.items():
                if matches(e.key):
                    shares[g] += e.self_cpu_time_total
                    break
        n_ops = sum(e.count for e in events if e.key.startswith("aten::")) / args.calls
        print(
            f"{kind} {args.size}: median U-Net call {1e3 * statistics.median(times):.2f} ms, "
            f"{n_ops:.0f} aten ops per call; self-CPU share: "
            + ", ".join(
                f"{g} {100 * v / total:.0f}% ({v / args.calls / 1e3:.2f} ms)" for g, v in shares.items()
            )
        )


if __name__ == "__main__":
    main()
