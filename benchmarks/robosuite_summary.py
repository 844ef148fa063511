"""Collect a robosuite CPU-budget run folder into one JSON and a Markdown table.

    python -m benchmarks.robosuite_summary ~/runs/robosuite/lift --output benchmarks/results/robosuite/lift.json

Reads, for each run NAME in the folder (as ``benchmarks/train_robosuite_cpu_budget.sh`` writes
them): ``NAME/checkpoints/last/pretrained_model/train_config.json``, ``NAME.log`` (training wall
time from LeRobot's progress bar), ``NAME.eval/eval_info.json``. Each row keeps the SDP settings
its table's rows differ in, so that a table says which SDP it measured.
"""

import argparse
import json
import re
from pathlib import Path

from benchmarks.common import provenance

# the SDP settings in which docs/robosuite.md's rows differ (defaults, or without the levers)
SDP_SETTINGS = ("snn_timesteps", "threshold_stagger", "norm_over_time", "condition_skip")


def training_seconds(log: Path) -> float | None:
    """The elapsed time of the last progress-bar update, e.g. ``2000/2000 [38:06<00:00``."""
    times = re.findall(r"\| (\d+)/(\d+) \[(?:(\d+):)?(\d+):(\d+)<", log.read_text(errors="replace"))
    done = [t for t in times if t[0] == t[1]]
    if not done:
        return None
    _, _, h, m, s = done[-1]
    return int(h or 0) * 3600 + int(m) * 60 + int(s)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    parser.add_argument("--output", type=Path, required=True)
    args = parser.parse_args()
    rows = []
    for eval_info in sorted(args.folder.glob("*.eval/eval_info.json")):
        name = eval_info.parent.name.removesuffix(".eval")
        train = json.loads(
            (args.folder / name / "checkpoints/last/pretrained_model/train_config.json").read_text()
        )
        overall = json.loads(eval_info.read_text())["overall"]
        policy = train["policy"]
        rows.append(
            {
                "run": name,
                "policy": policy["type"],
                "task": train["env"]["task"],
                "down_dims": policy["down_dims"],
                "steps": train["steps"],
                "batch_size": train["batch_size"],
                "seed": train["seed"],
                "train_s": training_seconds(args.folder / f"{name}.log"),
                "n_episodes": overall["n_episodes"],
                "pc_success": overall["pc_success"],
                "eval_s": overall["eval_s"],
                **{key: policy[key] for key in SDP_SETTINGS if key in policy},
            }
        )
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps({"provenance": provenance(), "runs": rows}, indent=2) + "\n")
    print(
        "| run | policy | task | steps | train s | success | episodes | eval s |\n|---|---|---|---|---|---|---|---|"
    )
    for r in rows:
        print(
            f"| {r['run']} | {r['policy']} | {r['task']} | {r['steps']} | {r['train_s']} | {r['pc_success']:.0f}% | "
            f"{r['n_episodes']} | {r['eval_s']:.0f} |"
        )


if __name__ == "__main__":
    main()
