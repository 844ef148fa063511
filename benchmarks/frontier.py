"""The accuracy-energy frontier: SDP and the ANN at several sizes, scored at equal energy.

    python -m benchmarks.frontier --dataset.root ~/data/pusht_keypoints --steps 400 --seed 1000 \\
        --tag frontier_s1000
    python -m benchmarks.frontier plot outputs/frontier/frontier_s*.json --output frontier.png

Every variant trains and is scored in ``benchmarks.ablation``'s in-memory harness (same data
split, batches, optimizer and held-out generated-action MSE; the same flags). Each result also
gets its denoiser's operations per denoising step, and their energy per action chunk of
``CHUNK_STEPS`` denoising steps (DDIM-10, the sampler of the Results) priced with the fp32 and
the int8 45 nm presets (``lerobot_sdp.energy``):

* SDP: synaptic operations (accumulates, at the firing rates measured over generated DDPM chunks
  for ``ENERGY_SAMPLES`` held-out frames) x E_AC + its float MACs x E_MAC;
* the ANN: the MACs of its U-Net x E_MAC, the same hooks counting them.

``eval`` rolls out the policies a run saved (``--save``) in gym-pusht with ``lerobot-eval``
(``--episodes`` episodes at each of ``--env-seeds``, each of ``--samplers``: DDIM-10 by default)
and adds their coverage and success to the run's JSON (``closed_loop``, with its own provenance).

``plot`` draws the held-out generated-action MSE and the held-out denoising loss, and where the
runs were evaluated the Push-T coverage and success, against energy per chunk (log axis), one
column per pricing, one colour per family with its Pareto frontier; variants run with several
seeds show their mean and their range.

    python -m benchmarks.frontier eval outputs/frontier/frontier_s1000.json --env-seeds 1000 2000
"""

import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import torch

from benchmarks import ablation
from benchmarks.common import provenance
from lerobot_sdp import SpikingDiffusionPolicy
from lerobot_sdp.energy import ENERGY_PRESETS_PJ, measure_energy
from lerobot_sdp.energy.counting import OperationCounter, count_ann_twin

PRICING = ("fp32-45nm", "int8-45nm")
CHUNK_STEPS = 10
ENERGY_SAMPLES = 32

DEFAULT_VARIANTS = [
    "ann down_dims=[16,32,64]",
    "ann down_dims=[32,64,128]",
    "ann down_dims=[64,128,256]",
    "sdp",
    "sdp snn_timesteps=2",
    "sdp down_dims=[32,64,128]",
    "sdp spike_rate_weight=0.5",
    "sdp spike_rate_weight=2.0",
]


def policy_energy(policy, config, held_out: dict, steps: int = CHUNK_STEPS) -> dict:
    """Operations per denoising step of one sample, and energy per chunk of ``steps`` denoising
    steps (uJ) at each pricing of all that runs at inference: the denoiser, the condition, a
    hybrid's refiner and an image policy's observation encoder. SDP's firing rates are measured
    with its sampler at its own ``num_inference_steps``; a refiner's steps are its MACs, counted
    as it runs; a float encoder's are its MACs (a spiking one's, its spikes)."""
    refiner_steps, refiner_macs, report = 0, 0.0, None
    if isinstance(policy, SpikingDiffusionPolicy):
        obs = {k: v[:ENERGY_SAMPLES] for k, v in held_out.items() if k.startswith("observation.")}
        torch.manual_seed(0)
        report = measure_energy(policy, [obs], progress=False)
        sops, macs, rate = report.sops, report.snn_float_macs, report.totals()["mean_firing_rate"]
        condition = report.condition_macs_per_chunk
        refiner_steps, refiner_macs = report.refiner_steps, report.refiner_macs_per_chunk
    else:
        unet = policy.diffusion.unet
        cond_dim = unet.down_modules[0][0].cond_encoder[-1].in_features - config.diffusion_step_embed_dim
        rows, condition = count_ann_twin(config, cond_dim)
        sops, macs, rate = 0.0, sum(r.macs for r in rows), None
    # the refiner's MACs run once per chunk in all: priced as the condition's are
    energy = chunk_energy(sops, macs, condition + refiner_macs, steps - refiner_steps)
    encoder = observation_encoder_energy(policy, held_out, report)
    return {
        "sops_per_step": sops,
        "float_macs_per_step": macs,
        "condition_macs_per_chunk": condition,
        "mean_firing_rate": rate,
        **({"refiner_steps": refiner_steps, "refiner_macs_per_chunk": refiner_macs} if refiner_steps else {}),
        **({"observation_encoder_uJ_per_chunk": encoder} if any(encoder.values()) else {}),
        "energy_uJ_per_chunk": {preset: energy[preset] + encoder[preset] for preset in PRICING},
    }


def observation_encoder_energy(policy, observations: dict, report=None) -> dict[str, float]:
    """uJ per chunk of an image policy's observation encoder at each pricing (0 without one):
    SDP's from its energy ``report`` (a spiking encoder's spikes counted), an ANN's as the MACs of
    its own encoder, run on one frame per camera, times ``n_obs_steps``."""
    encoder = getattr(policy.diffusion, "rgb_encoder", None)
    if encoder is None:
        return dict.fromkeys(PRICING, 0.0)
    if report is not None:
        return {p: report.chunk_parts(*ENERGY_PRESETS_PJ[p])["SDP"]["observation encoder"] for p in PRICING}
    cameras = list(policy.config.image_features)
    encoders = list(encoder) if isinstance(encoder, torch.nn.ModuleList) else [encoder] * len(cameras)
    macs = 0.0
    for key, camera_encoder in zip(cameras, encoders, strict=True):
        counter = OperationCounter(camera_encoder, spike_layers=set())
        with torch.no_grad():
            camera_encoder.eval()(observations[key][:1, 0])
        counter.remove()
        macs += sum(r.macs for r in counter.results()) * policy.config.n_obs_steps
    return {p: ENERGY_PRESETS_PJ[p][1] * macs * 1e-6 for p in PRICING}


def chunk_energy(
    sops: float, macs: float, condition_macs: float, steps: int = CHUNK_STEPS
) -> dict[str, float]:
    """uJ per chunk of ``steps`` denoising steps and one pass of the condition, at each pricing."""
    return {
        preset: (
            steps * (ENERGY_PRESETS_PJ[preset][0] * sops + ENERGY_PRESETS_PJ[preset][1] * macs)
            + ENERGY_PRESETS_PJ[preset][1] * condition_macs
        )
        * 1e-6
        for preset in PRICING
    }


def run_variant(name: str) -> dict:
    return ablation.run_variant(name, extra=policy_energy)


def family(result: dict) -> str:
    if result["policy"] == "ann":
        return "ANN (LeRobot diffusion)"
    overrides = result["overrides"]
    if overrides.get("init_from"):
        return "SDP + ANN warm start"
    if overrides.get("teacher_path"):
        return "SDP + ANN teacher"
    if overrides.get("spike_rate_weight"):
        return "SDP + spike budget"
    return "SDP"


COLORS = {
    "ANN (LeRobot diffusion)": "tab:gray",
    "SDP": "tab:orange",
    "SDP + spike budget": "tab:green",
    "SDP + ANN teacher": "tab:purple",
    "SDP + ANN warm start": "tab:blue",
    "SDP + float refiner": "tab:red",
}


METRICS = {  # name -> (axis label, higher is better)
    "coverage": ("Push-T coverage (max reward)", True),
    "success": ("Push-T success rate", True),
    "action_mse": ("held-out generated-action MSE", False),
    "held_out_loss": ("held-out denoising loss", False),
}


def lerobot_eval(
    policy: Path,
    steps: int,
    env_seed: int,
    episodes: int,
    out: Path,
    tool: list[str] | None = None,
    flags: tuple[str, ...] = (),
) -> dict:
    """Coverage and success of the saved policy ``policy`` in gym-pusht with DDIM-``steps``, on
    keypoints or on camera images as its inputs are: ``lerobot-eval``'s ``episodes`` episodes at
    ``env_seed`` into ``out``, or the ones already there.
    ``tool``: the command that takes ``lerobot-eval``'s arguments (default: ``lerobot-eval``);
    ``flags``: more of its arguments (e.g. ``--policy.refiner_steps=0``)."""
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_sdp.model_card import env_flags

    _, env = env_flags(PreTrainedConfig.from_pretrained(policy))  # the obs_type of its inputs
    command = [
        *(tool or [str(Path(sys.executable).parent / "lerobot-eval")]),
        f"--policy.path={policy}",
        *env.split(),
        f"--eval.n_episodes={episodes}",
        f"--eval.batch_size={episodes}",
        "--eval.use_async_envs=false",
        f"--seed={env_seed}",
        "--policy.noise_scheduler_type=DDIM",
        f"--policy.num_inference_steps={steps}",
        f"--output_dir={out}",
        *flags,
    ]
    if not (out / "eval_info.json").is_file():  # else: this very command ran already
        proc = subprocess.run(command, capture_output=True, text=True)
        if proc.returncode:
            raise RuntimeError(f"lerobot-eval failed for {policy}:\n{proc.stderr[-3000:]}")
    overall = json.loads((out / "eval_info.json").read_text())["overall"]
    if overall["n_episodes"] != episodes:
        raise ValueError(f"{out} holds {overall['n_episodes']} episodes, not {episodes}: remove it")
    return {
        "coverage": overall["avg_max_reward"],
        "success": overall["pc_success"] / 100,
        "n_episodes": overall["n_episodes"],
        "eval_s": overall["eval_s"],
    }


def closed_loop(path: Path, episodes: int, env_seeds: list[int], samplers: list[str]) -> None:
    """``lerobot-eval`` each policy the run ``path`` saved, with each DDIM sampler (``"DDIM-10"``)
    at each env seed, into ``path``'s results: ``closed_loop[sampler][env seed]``."""
    record = json.loads(path.read_text())
    folder = path.parent / path.stem
    for result in record["results"]:
        policy = folder / result["name"].replace(" ", "_")
        if not (policy / "config.json").is_file():
            raise FileNotFoundError(f"{policy}: no saved policy; run the frontier with --save first")
        for sampler in samplers:
            steps = int(sampler.removeprefix("DDIM-"))
            runs = result.setdefault("closed_loop", {}).setdefault(sampler, {})
            for env_seed in env_seeds:
                if str(env_seed) in runs:
                    continue
                out = policy.with_name(policy.name + ".eval") / f"ddim{steps}_seed{env_seed}"
                runs[str(env_seed)] = lerobot_eval(policy, steps, env_seed, episodes, out)
                print(
                    f"{result['name']:<40} {sampler} env seed {env_seed}: coverage "
                    f"{runs[str(env_seed)]['coverage']:.3f}, success {runs[str(env_seed)]['success']:.0%}"
                )
                record.setdefault("closed_loop_provenance", provenance())
                path.write_text(json.dumps(record, indent=2, default=str))  # after every eval: resumable


def reprice(path: Path, root: str) -> None:
    """Price the run ``path`` with this code's energy model, in place (``energy_provenance``).

    Float MACs and the condition's MACs follow from the architecture, so they are counted again
    on an untrained policy of each variant's config; the SOPs stay those measured on the trained
    policy. A first reprice keeps the pricing it replaces, which charged the condition's maps at
    every denoising step, as ``energy_uJ_per_chunk_condition_every_step``.
    """
    import argparse

    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.utils.feature_utils import dataset_to_policy_features

    record = json.loads(path.read_text())
    setup = argparse.Namespace(**record["setup"])
    meta = LeRobotDatasetMetadata(setup.repo_id, root=root)
    features = {k: f for k, f in dataset_to_policy_features(meta.features).items() if k in ablation.KEYS}
    for r in record["results"]:
        if "sops_per_step" not in r:
            raise SystemExit(f"{path}: {r['name']!r} has no energy counts; is it a frontier run?")
    for r in record["results"]:
        config = ablation.make_config(r["policy"], features, setup, r["overrides"])
        policy = (SpikingDiffusionPolicy if r["policy"] == "sdp" else DiffusionPolicy)(config)
        policy.diffusion.num_inference_steps = 1  # the counts wanted here are the same at every step
        g = torch.Generator().manual_seed(0)
        observations = {
            k: torch.rand(ENERGY_SAMPLES, config.n_obs_steps, *f.shape, generator=g) * 2 - 1
            for k, f in config.input_features.items()
        }
        counts = policy_energy(policy, config, observations)
        if "condition_macs_per_chunk" not in r:
            r["energy_uJ_per_chunk_condition_every_step"] = r["energy_uJ_per_chunk"]
        r["float_macs_per_step"] = counts["float_macs_per_step"]
        r["condition_macs_per_chunk"] = counts["condition_macs_per_chunk"]
        r["energy_uJ_per_chunk"] = chunk_energy(
            r["sops_per_step"], r["float_macs_per_step"], r["condition_macs_per_chunk"]
        )
        print(f"{path.name} {r['name']}: {r['energy_uJ_per_chunk']}")
    record["energy_provenance"] = provenance()
    path.write_text(json.dumps(record, indent=2, default=str))


def summarize(paths: list[Path]) -> list[dict]:
    """One row per variant and budget over every file: each metric's mean and range, mean energy, seeds."""
    rows = {}
    for path in paths:
        record = json.loads(Path(path).read_text())
        steps = record["setup"]["steps"]
        for r in record["results"]:
            row = rows.setdefault((r["name"], steps), {"name": r["name"], "family": family(r), "runs": []})
            row["runs"].append({"seed": record["setup"]["seed"], "steps": steps, **r})
    out = []
    for row in rows.values():
        runs = row["runs"]
        energy = {p: sum(run["energy_uJ_per_chunk"][p] for run in runs) / len(runs) for p in PRICING}
        rates = [run["mean_firing_rate"] for run in runs if run["mean_firing_rate"] is not None]
        summary = {
            "name": row["name"],
            "family": row["family"],
            "steps": runs[0]["steps"],
            "seeds": sorted(run["seed"] for run in runs),
            "energy_uJ_per_chunk": energy,
            "mean_firing_rate": sum(rates) / len(rates) if rates else None,
        }
        for run in runs:  # closed-loop scores: the mean over env seeds, one value per training seed
            evals = list(run.get("closed_loop", {}).get(f"DDIM-{CHUNK_STEPS}", {}).values())
            for metric in ("coverage", "success") if evals else ():
                run[metric] = sum(e[metric] for e in evals) / len(evals)
        episodes = [
            e["n_episodes"]
            for run in runs
            for e in run.get("closed_loop", {}).get(f"DDIM-{CHUNK_STEPS}", {}).values()
        ]
        if episodes:
            summary["closed_loop_episodes"] = sum(episodes)
        for metric in METRICS:
            values = [run[metric] for run in runs if metric in run]
            if len(values) < len(runs):
                continue  # not every seed has it: no mean over a part
            summary[metric] = sum(values) / len(values)
            summary[f"{metric}_range"] = [min(values), max(values)]
        out.append(summary)
    return sorted(out, key=lambda r: (r["steps"], r["family"], r["energy_uJ_per_chunk"][PRICING[0]]))


def pareto(rows: list[dict], preset: str, metric: str) -> list[dict]:
    """The rows no cheaper row beats on ``metric``, cheapest first."""
    sign = -1 if METRICS[metric][1] else 1
    front, best = [], float("inf")
    for row in sorted(rows, key=lambda r: r["energy_uJ_per_chunk"][preset]):
        if sign * row[metric] < best:
            front.append(row)
            best = sign * row[metric]
    return front


def label(name: str) -> str:
    name = re.sub(r"teacher_path=\S+", "teacher", name)
    name = re.sub(r"init_from=\S+", "warm start", name)
    name = name.replace("down_dims=", "").replace("teacher_weight=", "w=").replace("optimizer_lr=", "lr ")
    name = name.replace("spike_rate_weight=", "budget ").replace("snn_timesteps=", "T_S ")
    return name.replace(" spike_rate_target=", " above rate ")


def plot(
    rows: list[dict], path: Path, title: str, metrics=None, pricing=PRICING, sampler=f"DDIM-{CHUNK_STEPS}"
) -> None:
    """Each metric (rows of panels; ``metrics``: a subset of :data:`METRICS`) against energy per
    chunk at each pricing (columns; ``pricing``: a subset of :data:`PRICING`); ``sampler`` names
    the chunk's denoising steps on the axes.

    Each family's Pareto frontier is drawn as a line and its points are labelled (a row's
    ``label``, else its name); the points off it are drawn faint and left unlabelled, so that
    the labels stay legible.
    """
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = {m: METRICS[m] for m in (metrics or METRICS) if any(m in r for r in rows)}
    fig, axes = plt.subplots(
        len(metrics),
        len(pricing),
        figsize=(6 * len(pricing), 4.2 * len(metrics)),
        sharey="row",
        squeeze=False,
    )
    for (metric, (metric_name, higher)), axes_row in zip(metrics.items(), axes, strict=True):
        metric_name += f", {sampler}" if metric in ("coverage", "success") else ""
        for ax, preset in zip(axes_row, pricing, strict=True):
            for fam, color in COLORS.items():
                members = [r for r in rows if r["family"] == fam and metric in r]
                if not members:
                    continue
                front = pareto(members, preset, metric)
                xs = [r["energy_uJ_per_chunk"][preset] for r in front]
                ax.plot(xs, [r[metric] for r in front], color=color, lw=1, alpha=0.6)
                for i, r in enumerate(front):
                    x, y = r["energy_uJ_per_chunk"][preset], r[metric]
                    # points of one family often sit at one energy; SDP's sit by the ANN's: below them
                    offset = (4, (3 if fam.startswith("ANN") else -11) - 8 * (i % 2))
                    ax.annotate(
                        r.get("label") or label(r["name"]),
                        (x, y),
                        fontsize=6,
                        xytext=offset,
                        textcoords="offset points",
                    )
                for r in members:  # points off the frontier stay unlabelled and faint: the table names them
                    x, y = r["energy_uJ_per_chunk"][preset], r[metric]
                    lo, hi = r[f"{metric}_range"]
                    alpha = 1.0 if r in front else 0.35
                    ax.errorbar(
                        x, y, yerr=[[y - lo], [hi - y]], fmt="o", color=color, ms=5, capsize=2, alpha=alpha
                    )
                ax.plot([], [], "o-", color=color, label=fam)
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
            ax.set_xlabel(f"denoiser energy per action chunk, uJ ({sampler}, {preset}; log)")
            ax.set_title(f"{metric_name}, priced {preset}", fontsize=9)
            ax.grid(alpha=0.3, which="both")
        axes_row[0].set_ylabel(f"{metric_name} ({'higher' if higher else 'lower'} is better)", fontsize=8)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(textwrap.fill(title, 80 * len(pricing)), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["eval"]:
        import argparse

        parser = argparse.ArgumentParser(prog="python -m benchmarks.frontier eval")
        parser.add_argument("results", nargs="+", type=Path, help="JSON files of runs made with --save")
        parser.add_argument("--episodes", type=int, default=50, help="episodes per env seed")
        parser.add_argument("--env-seeds", type=int, nargs="+", default=[1000, 2000])
        parser.add_argument(
            "--samplers", nargs="+", default=["DDIM-10"], choices=["DDIM-10", "DDIM-6", "DDIM-4", "DDIM-2"]
        )
        args = parser.parse_args(argv[1:])
        if args.episodes < 1:
            parser.error(f"--episodes must be >= 1, got {args.episodes}")
        for path in args.results:
            closed_loop(path, args.episodes, args.env_seeds, args.samplers)
        return
    if argv[:1] == ["reprice"]:
        import argparse

        parser = argparse.ArgumentParser(prog="python -m benchmarks.frontier reprice")
        parser.add_argument("results", nargs="+", type=Path, help="JSON files written by this script")
        parser.add_argument("--dataset.root", dest="root", required=True, help="for the features")
        args = parser.parse_args(argv[1:])
        for path in args.results:
            reprice(path, args.root)
        return
    if argv[:1] == ["plot"]:
        import argparse

        parser = argparse.ArgumentParser(prog="python -m benchmarks.frontier plot")
        parser.add_argument("results", nargs="+", type=Path, help="JSON files written by this script")
        parser.add_argument("--output", type=Path, required=True, help="the figure; its .json beside it")
        parser.add_argument(
            "--metrics", nargs="+", choices=list(METRICS), help="rows of panels (default: all)"
        )
        parser.add_argument("--pricing", nargs="+", choices=list(PRICING), default=list(PRICING))
        args = parser.parse_args(argv[1:])
        rows = summarize(args.results)
        first = json.loads(args.results[0].read_text())["setup"]
        seeds = sorted({s for r in rows for s in r["seeds"]})
        steps = sorted({r["steps"] for r in rows})
        title = (
            f"Push-T, {'/'.join(map(str, steps))} training steps, batch {first['batch_size']}, "
            f"seeds {', '.join(map(str, seeds))}; points: mean, bars: range over seeds; "
            "lines: each family's Pareto frontier"
        )
        plot(rows, args.output, title, args.metrics, args.pricing)
        summary = {"sources": [str(p) for p in args.results], "rows": rows}
        args.output.with_suffix(".json").write_text(json.dumps(summary, indent=2))
        print(f"wrote {args.output} and {args.output.with_suffix('.json')}")
        return
    ablation.main(argv, run=run_variant, variants=DEFAULT_VARIANTS, tag="frontier")


if __name__ == "__main__":
    main()
