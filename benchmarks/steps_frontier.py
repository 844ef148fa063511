"""The accuracy-energy front over width and denoising steps: trained checkpoints at DDIM-2 to 10.

    python -m benchmarks.steps_frontier eval benchmarks/results/steps_frontier/train_with_teacher.json \\
        --dataset.root outputs/data/pusht_keypoints \\
        --policy "ANN (64,128,256)=outputs/train_with_teacher/ann/checkpoints/last/pretrained_model" \\
        --policy "SDP recipe (64,128,256)=outputs/train_with_teacher/sdp/checkpoints/last/pretrained_model" \\
        --samplers DDIM-2 DDIM-4 DDIM-6 DDIM-10 --env-seeds 1000 2000 3000 --episodes 100
    python -m benchmarks.steps_frontier plot benchmarks/results/steps_frontier/*.json \\
        --output benchmarks/results/steps_frontier/steps_frontier.png
    python -m benchmarks.steps_frontier trend benchmarks/results/budget_trend/*.json \\
        --output benchmarks/results/budget_trend/budget_trend.png

A policy's energy per action chunk falls with its denoising steps as fast as with its width, so
each (policy, sampler) pair is one point of its family's front. ``eval`` takes saved policies
(``lerobot-train``'s ``pretrained_model`` folders, or ``benchmarks.frontier --save``'s), and for
each sampler:

* prices a chunk of that many steps at fp32 and int8 (``benchmarks.frontier.policy_energy``:
  SDP's firing rates measured with that very sampler on ``--energy-samples`` dataset frames;
  the ANN's MACs counted on its U-Net; an image policy's encoder included);
* runs ``lerobot-eval`` with ``--policy.num_inference_steps`` at each env seed.

A hybrid SDP (``refiner_path``) is priced and scored with its float refiner for the checkpoint's
``refiner_steps``, or ``--refiner-steps`` (0: SDP alone, from the same checkpoint).

The record is written after every evaluation, so a stopped run resumes where it stopped.
``plot`` draws coverage and success against energy, and each family's Pareto front over all
its points: a point per (family, widths, steps, sampler) over the training seeds its records
name (``training``), else per (policy, sampler); its mean over env seeds (then training seeds),
its bar the range of the scores behind it. ``trend`` draws coverage and success against
``lerobot-train``'s steps (each record names the steps and seed the policy was trained with), a
point per (family, widths, steps): the mean over training seeds, its bar their range.
"""

import argparse
import json
from pathlib import Path

import torch
from lerobot.policies.factory import make_pre_post_processors

from benchmarks import frontier
from benchmarks.common import provenance

SAMPLERS = ("DDIM-2", "DDIM-4", "DDIM-6", "DDIM-10")


def load_policy(path: Path, steps: int, refiner_steps: int | None = None):
    """The saved policy at ``path`` with the sampler ``lerobot_eval`` gives it: DDIM-``steps``, and
    a hybrid SDP's refiner for its last ``refiner_steps`` (None: the checkpoint's)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    from lerobot_sdp import SpikingDiffusionPolicy

    config = PreTrainedConfig.from_pretrained(path)
    cls = {"sdp": SpikingDiffusionPolicy, "diffusion": DiffusionPolicy}.get(config.type)
    if cls is None:
        raise ValueError(f"{path}: a {config.type!r} policy; this benchmark prices 'sdp' and 'diffusion'")
    config.noise_scheduler_type, config.num_inference_steps = "DDIM", steps
    if refiner_steps is not None:
        config.refiner_steps = refiner_steps
    return cls.from_pretrained(path, config=config)


def family(policy) -> str:
    config = policy.config
    if config.type == "diffusion":
        return "ANN (LeRobot diffusion)"
    if policy.refined_timesteps():
        return "SDP + float refiner"
    return frontier.family(
        {
            "policy": "sdp",
            "overrides": {k: getattr(config, k) for k in ("init_from", "teacher_path", "spike_rate_weight")},
        }
    )


def price(
    path: Path, steps: int, repo_id: str, root: str, samples: int, refiner_steps: int | None = None
) -> dict:
    """``frontier.policy_energy`` of the policy at ``path`` for a chunk of DDIM-``steps``."""
    from lerobot_sdp.energy.cli import load_batches

    policy = load_policy(path, steps, refiner_steps)
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=str(path))
    batch = load_batches(policy, preprocessor, repo_id, root, 1, samples, seed=0)[0]
    energy = frontier.policy_energy(policy, policy.config, batch, steps)
    if energy.get("refiner_steps"):
        energy["refiner_down_dims"] = list(policy.config.refiner_down_dims)
    return {"family": family(policy), "down_dims": list(policy.config.down_dims), **energy}


def training(path: Path) -> dict | None:
    """The steps, seed and batch size that ``lerobot-train`` trained the policy at ``path`` with
    (its ``train_config.json``); None for a policy saved otherwise."""
    config = path / "train_config.json"
    if not config.is_file():
        return None
    train = json.loads(config.read_text())
    return {k: train.get(k) for k in ("steps", "seed", "batch_size")}


def evaluate(args) -> None:
    record = json.loads(args.record.read_text()) if args.record.is_file() else {"policies": []}
    args.record.parent.mkdir(parents=True, exist_ok=True)
    record.setdefault("provenance", provenance())
    record["setup"] = {k: v for k, v in vars(args).items() if k not in ("record", "policy", "command")}
    by_name = {p["name"]: p for p in record["policies"]}
    for spec in args.policy:
        name, sep, path = spec.partition("=")
        if not sep or not (Path(path) / "config.json").is_file():
            raise SystemExit(
                f"--policy {spec!r}: give NAME=FOLDER, a folder with a saved policy's config.json"
            )
        entry = by_name.setdefault(
            name,
            {
                "name": name,
                "path": path,
                "refiner_steps": args.refiner_steps,
                "training": training(Path(path)),
                "samplers": {},
            },
        )
        if entry not in record["policies"]:
            record["policies"].append(entry)
    for entry in record["policies"]:
        if entry["name"] not in [s.partition("=")[0] for s in args.policy]:
            continue
        path = Path(entry["path"])
        refiner_steps = entry.get("refiner_steps")
        flags = () if refiner_steps is None else (f"--policy.refiner_steps={refiner_steps}",)
        for sampler in args.samplers:
            steps = int(sampler.removeprefix("DDIM-"))
            point = entry["samplers"].setdefault(sampler, {})
            if "energy_uJ_per_chunk" not in point:
                torch.manual_seed(0)
                point.update(price(path, steps, args.repo_id, args.root, args.energy_samples, refiner_steps))
                args.record.write_text(json.dumps(record, indent=2, default=str))
            runs = point.setdefault("closed_loop", {})
            for env_seed in args.env_seeds:
                if str(env_seed) in runs:
                    continue
                out = (
                    args.record.parent
                    / args.record.stem
                    / entry["name"].replace(" ", "_")
                    / f"ddim{steps}_seed{env_seed}"
                )
                runs[str(env_seed)] = frontier.lerobot_eval(
                    path, steps, env_seed, args.episodes, out, flags=flags
                )
                print(
                    f"{entry['name']:<32} {sampler:<8} env seed {env_seed}: coverage "
                    f"{runs[str(env_seed)]['coverage']:.3f}, success {runs[str(env_seed)]['success']:.0%}, "
                    f"{point['energy_uJ_per_chunk']['fp32-45nm']:.1f} uJ",
                    flush=True,
                )
                args.record.write_text(json.dumps(record, indent=2, default=str))  # resumable


def short_name(family: str) -> str:
    return {"ANN (LeRobot diffusion)": "ANN", "SDP + float refiner": "hybrid"}.get(family, "SDP")


def point_name(key: tuple, short: bool = False) -> str:
    """A point of :func:`seed_groups` by family, widths and sampler, a hybrid's refiner as
    ``+(its widths)x(its steps)``: "hybrid (64,128,256)+(16,32,64)x2 DDIM-4"; ``short``, for a
    figure's labels, names each U-Net by its first width: "hybrid 64+16x2 DDIM-4"."""
    family, widths, _, sampler, refiner = key

    def unet(dims):
        return str(dims[0]) if short else f"({','.join(map(str, dims))})"

    name = f"{short_name(family)} {unet(widths)}"
    if refiner:
        name += f"+{unet(refiner[1])}x{refiner[0]}"
    return f"{name} {sampler}"


def seed_groups(paths: list[Path], trained_only: bool = False) -> dict:
    """The scores in ``paths`` by point: a policy that records its ``lerobot-train`` steps and seed
    (``training``) is one training seed of the point (family, widths, steps, sampler, and a
    hybrid's refiner steps and widths); any other policy (refused with ``trained_only``) is a
    point of its own per sampler, as is each point of a ``benchmarks.research.hybrid_screen``
    record. Each point maps its training seeds
    (None: untrained) to the policy's path, energy and scores by env seed; two records of one
    policy pool their env seeds, and a second policy of the same seed is refused."""
    groups = {}
    for path in paths:
        record = json.loads(Path(path).read_text())
        points = []
        for entry in record.get("policies", []):
            train = entry.get("training")
            if train is None and trained_only:
                raise SystemExit(f"{path}: {entry['name']!r} records no lerobot-train steps and seed")
            for sampler, point in entry["samplers"].items():
                refiner = point.get("refiner_steps") or None  # a hybrid at refiner_steps=0 is SDP alone
                if refiner:
                    refiner = (refiner, tuple(point["refiner_down_dims"]))
                key = (
                    (point["family"], tuple(point["down_dims"]), train["steps"], sampler, refiner)
                    if train
                    else (f"{entry['name']} {sampler}",)
                )
                points.append((key, train["seed"] if train else None, entry["path"], point))
        points += [((p["name"],), None, None, p) for p in record.get("points", [])]
        for key, seed, policy, point in points:
            group = groups.setdefault(key, {"family": point["family"], "seeds": {}})
            cell = group["seeds"].setdefault(
                seed, {"path": policy, "runs": {}, "energy": point["energy_uJ_per_chunk"]}
            )
            if cell["path"] != policy:
                raise SystemExit(
                    f"{path}: {policy} is a second policy of training seed {seed} at {key}; "
                    f"the first is {cell['path']}"
                )
            for env_seed, run in point.get("closed_loop", {}).items():  # one policy's env seeds, pooled
                cell["runs"].setdefault(env_seed, run)
    for group in groups.values():
        group["seeds"] = {seed: cell for seed, cell in group["seeds"].items() if cell["runs"]}
    return {key: group for key, group in groups.items() if group["seeds"]}


def mean_energy(cells) -> dict:
    """The mean energy per chunk of ``cells`` at each pricing: a spiking policy's firing rates, so
    its energy, vary by seed."""
    cells = list(cells)
    return {preset: sum(c["energy"][preset] for c in cells) / len(cells) for preset in cells[0]["energy"]}


def seed_mean(cell: dict, metric: str) -> float:
    return sum(r[metric] for r in cell["runs"].values()) / len(cell["runs"])


def rows(paths: list[Path]) -> list[dict]:
    """One row per point of :func:`seed_groups`: energy, and coverage and success as the mean over
    each training seed's env seeds, then over the training seeds, with their range over every
    score behind them (one per policy and env seed)."""
    out = []
    for key, group in seed_groups(paths).items():
        seeds = group["seeds"]
        trained = None not in seeds
        row = {
            "name": point_name(key) if trained else key[0],
            "label": point_name(key, short=True) if trained else None,
            "family": group["family"],
            "energy_uJ_per_chunk": mean_energy(seeds.values()),
            "train_seeds": sorted(seeds) if trained else None,
            "env_seeds": sorted({e for cell in seeds.values() for e in cell["runs"]}),
            "closed_loop_episodes": sum(r["n_episodes"] for c in seeds.values() for r in c["runs"].values()),
        }
        for metric in ("coverage", "success"):
            per_seed = [seed_mean(c, metric) for c in seeds.values()]
            scores = [r[metric] for c in seeds.values() for r in c["runs"].values()]
            row[metric] = sum(per_seed) / len(per_seed)
            row[f"{metric}_range"] = [min(scores), max(scores)]
        out.append(row)
    return sorted(out, key=lambda r: (r["family"], r["energy_uJ_per_chunk"]["fp32-45nm"]))


def trend(paths: list[Path], sampler: str) -> list[dict]:
    """One row per (family, widths, training steps) at ``sampler``: each training seed's coverage
    and success (mean over its env seeds), and their mean and range over training seeds."""
    groups = seed_groups(paths, trained_only=True)
    out = []
    for key in sorted((k for k in groups if len(k) > 1 and k[3] == sampler), key=lambda k: k[:3]):
        fam, widths, steps = key[:3]
        cells = groups[key]["seeds"]
        seeds = {
            seed: {
                "coverage": seed_mean(c, "coverage"),
                "success": seed_mean(c, "success"),
                "episodes": sum(r["n_episodes"] for r in c["runs"].values()),
                "env_seeds": sorted(c["runs"]),
            }
            for seed, c in cells.items()
        }
        row = {"family": fam, "down_dims": list(widths), "train_steps": steps, "train_seeds": seeds}
        for metric in ("coverage", "success"):
            values = [s[metric] for s in seeds.values()]
            row[metric] = sum(values) / len(values)
            row[f"{metric}_range"] = [min(values), max(values)]
        row["energy_uJ_per_chunk"] = mean_energy(cells.values())
        out.append(row)
    return out


def plot_trend(rows: list[dict], path: Path, sampler: str) -> None:
    """Coverage and success against training steps, a line per (family, widths): the mean over
    training seeds, its bar their range, each seed a faint dot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    lines = sorted({(r["family"], tuple(r["down_dims"])) for r in rows})
    for ax, metric in zip(axes, ("coverage", "success"), strict=True):
        for k, (fam, widths) in enumerate(lines):
            color = frontier.COLORS.get(fam, "black")
            members = sorted(
                (r for r in rows if (r["family"], tuple(r["down_dims"])) == (fam, widths)),
                key=lambda r: r["train_steps"],
            )
            shift = 1 + 0.04 * (k - (len(lines) - 1) / 2)  # side by side at each budget (log axis)
            xs, ys = [r["train_steps"] * shift for r in members], [r[metric] for r in members]
            lo = [y - r[f"{metric}_range"][0] for y, r in zip(ys, members, strict=True)]
            hi = [r[f"{metric}_range"][1] - y for y, r in zip(ys, members, strict=True)]
            ax.errorbar(xs, ys, yerr=[lo, hi], fmt="o-", color=color, capsize=3, label=f"{fam} {widths}")
            for r in members:
                values = [s[metric] for s in r["train_seeds"].values()]
                ax.plot([r["train_steps"] * shift] * len(values), values, ".", color=color, alpha=0.35)
        ax.set_xscale("log")
        ticks = sorted({r["train_steps"] for r in rows})
        ax.set_xticks(ticks, [f"{t // 1000}k" if t % 1000 == 0 else str(t) for t in ticks])
        ax.minorticks_off()
        ax.set_xlabel("lerobot-train steps (log)")
        ax.set_title(f"{frontier.METRICS[metric][0]}, {sampler}", fontsize=9)
        ax.grid(alpha=0.3)
    seeds = sorted({s for r in rows for s in r["train_seeds"]})
    episodes = sorted({s["episodes"] for r in rows for s in r["train_seeds"].values()})
    axes[0].legend(fontsize=7)
    fig.suptitle(
        f"Push-T against training budget; points: mean over training seeds {', '.join(map(str, seeds))} "
        f"({'/'.join(map(str, episodes))} episodes each), bars: their range, dots: each seed",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.steps_frontier", description=__doc__.split("\n\n")[0]
    )
    sub = parser.add_subparsers(dest="command", required=True)
    ev = sub.add_parser("eval", help="price and lerobot-eval each policy at each sampler")
    ev.add_argument("record", type=Path, help="the JSON to write (resumed when it exists)")
    ev.add_argument("--policy", action="append", required=True, help="NAME=FOLDER of a saved policy; repeat")
    ev.add_argument("--dataset.repo_id", dest="repo_id", default="local/pusht_keypoints")
    ev.add_argument("--dataset.root", dest="root", required=True, help="frames for SDP's firing rates")
    ev.add_argument("--samplers", nargs="+", default=list(SAMPLERS), choices=SAMPLERS)
    ev.add_argument("--env-seeds", type=int, nargs="+", default=[1000, 2000, 3000])
    ev.add_argument("--episodes", type=int, default=100, help="episodes per env seed")
    ev.add_argument("--energy-samples", type=int, default=frontier.ENERGY_SAMPLES)
    ev.add_argument(
        "--refiner-steps",
        type=int,
        default=None,
        help="a hybrid SDP's refiner steps for these policies (0: SDP alone; default: the checkpoint's)",
    )
    pl = sub.add_parser("plot", help="coverage and success against energy, each family's front")
    pl.add_argument("records", nargs="+", type=Path)
    pl.add_argument("--output", type=Path, required=True, help="the figure; its .json beside it")
    tr = sub.add_parser("trend", help="coverage and success against training steps, over training seeds")
    tr.add_argument("records", nargs="+", type=Path)
    tr.add_argument("--sampler", default="DDIM-10", choices=SAMPLERS)
    tr.add_argument("--output", type=Path, required=True, help="the figure; its .json beside it")
    args = parser.parse_args(argv)
    if args.command == "eval":
        if args.episodes < 1:
            parser.error(f"--episodes must be >= 1, got {args.episodes}")
        evaluate(args)
        return
    if args.output.with_suffix(".json").resolve() in [p.resolve() for p in args.records]:
        parser.error(
            f"--output {args.output}: its .json would overwrite the record it reads; name it otherwise"
        )
    if args.command == "trend":
        table = trend(args.records, args.sampler)
        for r in table:
            print(
                f"{r['family']} {tuple(r['down_dims'])} {r['train_steps']} steps, training seeds "
                f"{sorted(r['train_seeds'])}: coverage {r['coverage']:.3f} [{r['coverage_range'][0]:.3f}, "
                f"{r['coverage_range'][1]:.3f}], success {r['success']:.1%} [{r['success_range'][0]:.0%}, "
                f"{r['success_range'][1]:.0%}]"
            )
        plot_trend(table, args.output, args.sampler)
        args.output.with_suffix(".json").write_text(
            json.dumps({"sources": [str(p) for p in args.records], "rows": table}, indent=2)
        )
        print(f"wrote {args.output} and {args.output.with_suffix('.json')}")
        return
    table = rows(args.records)
    seeds = sorted({s for r in table for s in r["env_seeds"]})
    train_seeds = sorted({s for r in table for s in r["train_seeds"] or []})
    title = (
        f"Push-T, each policy at DDIM-2/4/6/10; points: mean over env seeds {', '.join(seeds)}"
        + (f" and training seeds {', '.join(map(str, train_seeds))}" if train_seeds else "")
        + ", bars: the range of their scores per env seed; lines: each family's Pareto front"
    )
    frontier.plot(table, args.output, title, ["coverage", "success"], sampler="DDIM-2 to 10")
    args.output.with_suffix(".json").write_text(
        json.dumps({"sources": [str(p) for p in args.records], "rows": table}, indent=2)
    )
    print(f"wrote {args.output} and {args.output.with_suffix('.json')}")


if __name__ == "__main__":
    main()
