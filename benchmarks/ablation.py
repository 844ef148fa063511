"""Screen policy variants at a fixed budget on the real Push-T demonstrations, in memory.

    python -m benchmarks.ablation --dataset.root ~/data/pusht_keypoints --steps 400 --jobs 2 \\
        --variants "sdp" "sdp snn_timesteps=2" "ann"

A variant is a policy and config fields (:func:`parse_variant`). The converted dataset is read
once (LeRobot's ``LeRobotDataset`` with the policy's delta timestamps, normalized by LeRobot's
preprocessor from the dataset statistics) and held in memory; every variant then trains in its
own process with one torch thread, ``--jobs`` at a time, on episodes 0-195 with the same batches
(same seed), and is scored on the held-out episodes 196-205:

* held-out loss: the policy's own training loss (noise MSE for epsilon prediction) on every
  held-out frame, with fixed noise and timesteps;
* generated-action MSE: DDPM-100 action chunks for ``--eval-samples`` held-out frames against
  the recorded actions, normalized action space, the ``n_action_steps`` executed actions, so
  it compares epsilon and sample prediction and SNN and ANN on one scale;
* the threshold spread, firing rate and the number of parameter tensors whose gradient was
  exactly zero on the last step (frozen blocks);
* with ``--ema-power``, both scores again for an exponential moving average of the weights
  (``ema_*`` keys), tracked beside the trained ones.

The optimizer and LR schedule are the config's own presets (Adam, cosine), warmup included:
500 steps, as ``lerobot-train`` trains (``--warmup`` sets another). Writes ``<tag>.json`` and
``<tag>.png`` to ``--output``.
"""

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

import torch
from diffusers.training_utils import EMAModel
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.feature_utils import dataset_to_policy_features
from torch import nn
from tqdm import tqdm

from benchmarks.common import provenance
from lerobot_sdp import SpikingDiffusionConfig, SpikingDiffusionPolicy

DEFAULT_VARIANTS = [
    "ann",
    "sdp",
    "sdp threshold_mode=fixed",
    "sdp snn_timesteps=2",
    "sdp condition_skip=false",
    "sdp threshold_stagger=0 norm_over_time=false",
]


def parse_variant(spec: str) -> tuple[str, dict]:
    """``"sdp snn_timesteps=2 lif_tau=1.0"`` -> ("sdp", {"snn_timesteps": 2, "lif_tau": 1.0}).

    The first word is the policy (``sdp``: :class:`SpikingDiffusionConfig`'s defaults; ``ann``:
    LeRobot's ``diffusion`` with the recipe's choices, sample prediction and lr 1e-3); every other
    word is ``field=value`` for a field of that config, the value read as JSON (``true``,
    ``0.5``, ``[64, 128, 256]``) or else as a string.
    """
    kind, *pairs = spec.split()
    if kind not in ("sdp", "ann"):
        raise ValueError(f"variant {spec!r}: the first word must be 'sdp' or 'ann', got {kind!r}")
    fields = (SpikingDiffusionConfig if kind == "sdp" else DiffusionConfig).__dataclass_fields__
    overrides = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or key not in fields:
            raise ValueError(
                f"variant {spec!r}: {pair!r} is not field=value for a field of the {kind} config"
            )
        try:
            overrides[key] = json.loads(text)
        except json.JSONDecodeError:
            overrides[key] = text
    return kind, overrides


def progress_label(name: str) -> str:
    """A variant's name with each path value cut to its last two parts: the overrides that tell
    variants apart (a spike target after a teacher's path) stay on the progress bar's line."""
    words = []
    for word in name.split():
        key, sep, value = word.partition("=")
        if sep and "/" in value:
            value = "/".join(Path(value).parts[-2:])
        words.append(key + sep + value)
    return " ".join(words)


def make_config(kind: str, features: dict, args, overrides: dict):
    common = dict(
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
        device="cpu",
        down_dims=tuple(args.down_dims),
        diffusion_step_embed_dim=args.embed,
        n_obs_steps=2,
        horizon=16,
        n_action_steps=8,
        scheduler_warmup_steps=args.warmup,
        pretrained_backbone_weights=None,
    )
    if "down_dims" in overrides:  # a variant's own width
        overrides = {**overrides, "down_dims": tuple(overrides["down_dims"])}
    if kind == "ann":
        # configs/diffusion_pusht_keypoints.json: SDP's normalization (ENV included), sample, lr 1e-3
        mapping = dict.fromkeys(("STATE", "ENV", "ACTION"), NormalizationMode.MIN_MAX)
        ann = dict(
            normalization_mapping={"VISUAL": NormalizationMode.MEAN_STD, **mapping},
            prediction_type="sample",
            optimizer_lr=1e-3,
        )
        return DiffusionConfig(**{**common, **ann, **overrides})
    return SpikingDiffusionConfig(**{**common, **overrides})


def load_split(
    meta: LeRobotDatasetMetadata, config, episodes: list[int], drop_last: int = 0
) -> dict[str, torch.Tensor]:
    """The frames of ``episodes`` with their observation/action windows, normalized, in memory;
    without the last ``drop_last`` frames of each episode, as ``lerobot-train``'s sampler leaves
    out ``drop_n_last_frames`` (windows whose actions run mostly past the episode's end)."""
    dataset = LeRobotDataset(
        meta.repo_id,
        root=meta.root,
        episodes=episodes,
        delta_timestamps=resolve_delta_timestamps(config, meta),
    )
    preprocessor, _ = make_pre_post_processors(config, dataset_stats=meta.stats)
    keys = [*config.input_features, "action", "action_is_pad"]
    parts = {k: [] for k in keys}
    lengths = torch.as_tensor(meta.episodes["length"])
    loader = torch.utils.data.DataLoader(dataset, batch_size=512, num_workers=2)
    for batch in tqdm(loader, desc=f"loading episodes {episodes[0]}-{episodes[-1]}"):
        keep = batch["frame_index"] < lengths[batch["episode_index"]] - drop_last
        batch = preprocessor(batch)
        for k in keys:
            parts[k].append(batch[k][keep])
    return {k: torch.cat(v) for k, v in parts.items()}


KEYS = ("observation.state", "observation.environment_state", "action")  # the keypoint features
DATA = {}  # filled before the worker processes fork, so they share it instead of receiving copies


def run_variant(name: str, spec: str | None = None, init=None, extra=None) -> dict:
    """Train the variant ``spec`` (default: ``name``) and score it.

    ``init(policy)`` runs after it is built; ``extra(policy, config, held_out)`` after it is scored,
    and its dict joins the result. With ``--save`` the trained policy is saved (``save_pretrained``)
    to ``<output>/<tag>/<name with spaces as _>`` with its processors: a checkpoint that
    ``lerobot-eval --policy.path`` runs.
    """
    kind, overrides = parse_variant(spec or name)
    args, features, train, held_out = DATA["args"], DATA["features"], DATA["train"], DATA["held_out"]
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    config = make_config(kind, features, args, overrides)
    policy = (SpikingDiffusionPolicy if kind == "sdp" else DiffusionPolicy)(config)
    if init is not None:
        init(policy)
    optimizer_config = config.get_optimizer_preset()
    optimizer = optimizer_config.build(policy.get_optim_params())
    scheduler = config.get_scheduler_preset().build(optimizer, args.steps)
    data_gen = torch.Generator().manual_seed(args.seed)
    n_train = len(train["action"])
    # Chi et al.'s EMA (their EMAModel's warmup: decay 1 - (1 + step)^-power, at most 0.9999)
    ema = (
        EMAModel(policy.parameters(), decay=0.9999, use_ema_warmup=True, power=args.ema_power)
        if args.ema_power
        else None
    )
    curve, start = [], time.perf_counter()
    policy.train()
    progress = tqdm(range(1, args.steps + 1), desc=f"training {progress_label(name)}", mininterval=30)
    for step in progress:
        idx = torch.randint(n_train, (args.batch_size,), generator=data_gen)
        loss, _ = policy.forward({k: v[idx] for k, v in train.items()})
        optimizer.zero_grad()
        loss.backward()
        if step == args.steps:  # one scan at the end, not a device sync per parameter every step
            zero_grad_tensors = [
                n for n, p in policy.named_parameters() if p.grad is not None and not p.grad.any()
            ]
        nn.utils.clip_grad_norm_(policy.parameters(), optimizer_config.grad_clip_norm)
        optimizer.step()
        scheduler.step()
        if ema is not None:
            ema.step(policy.parameters())
        if step % 50 == 0 or step == args.steps:
            curve.append({"step": step, "loss": loss.item()})
            progress.set_postfix(loss=f"{curve[-1]['loss']:.4f}", refresh=False)
    train_s = time.perf_counter() - start
    result = {
        "name": name,
        "policy": kind,
        "overrides": overrides,
        "train_s": train_s,
        "final_train_loss": curve[-1]["loss"],
        "curve": curve,
        "zero_grad_tensors_last_step": len(zero_grad_tensors),
        "zero_grad_examples": zero_grad_tensors[:8],
    }
    if kind == "sdp":
        result.update(policy.spiking_diagnostics())
    result.update(score(policy, config, held_out, args))
    if ema is not None:  # the averaged weights, scored the same way
        ema.copy_to(policy.parameters())
        result.update({f"ema_{k}": v for k, v in score(policy, config, held_out, args).items()})
    if extra is not None:
        result.update(extra(policy, config, held_out))
    if args.save:  # weights, config and the processors with the dataset's statistics
        folder = args.output / args.tag / name.replace(" ", "_")
        policy.save_pretrained(folder)
        for processor in make_pre_post_processors(config, dataset_stats=DATA["stats"]):
            processor.save_pretrained(folder)
    print(
        f"{name:<26} held-out loss {result['held_out_loss']:.4f}  action MSE {result['action_mse']:.4f}  "
        f"train {train_s:.0f} s  zero-grad tensors {len(zero_grad_tensors)}"
        + (f"  EMA: {result['ema_held_out_loss']:.4f} / {result['ema_action_mse']:.4f}" if ema else ""),
        flush=True,
    )
    return result


def score(policy, config, held_out: dict, args) -> dict:
    """Held-out loss on every held-out frame and generated-action MSE on ``--eval-samples`` of them."""
    policy.eval()
    result = {}
    with torch.no_grad():
        torch.manual_seed(args.seed + 1)
        n, total = len(held_out["action"]), 0.0
        for i in range(0, n, 256):
            chunk = {k: v[i : i + 256] for k, v in held_out.items()}
            total += policy.forward(chunk)[0].item() * len(chunk["action"])
        result["held_out_loss"] = total / n
        g = torch.Generator().manual_seed(args.seed + 2)
        idx = torch.randperm(n, generator=g)[: args.eval_samples]
        batch = {k: v[idx] for k, v in held_out.items()}
        torch.manual_seed(args.seed + 3)
        obs = {k: v for k, v in batch.items() if k.startswith("observation.")}
        policy.reset()
        pred = policy.predict_action_chunk(obs)
        lo, hi = config.n_obs_steps - 1, config.n_obs_steps - 1 + config.n_action_steps
        valid = ~batch["action_is_pad"][:, lo:hi]
        result["action_mse"] = ((pred - batch["action"][:, lo:hi]) ** 2).mean(-1)[valid].mean().item()
    return result


def plot(results: list[dict], path: Path, title: str):
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = sorted(results, key=lambda r: r["action_mse"])
    fig, ax = plt.subplots(figsize=(10, 0.28 * len(results) + 1.5))
    colors = ["tab:gray" if r["policy"] == "ann" else "tab:orange" for r in results]
    values = [r["action_mse"] for r in results]
    ax.barh([r["name"] for r in results], values, color=colors)
    for i, v in enumerate(values):
        ax.text(v * 1.03, i, f"{v:.3f}", va="center", fontsize=7)
    ax.invert_yaxis()
    # log scale only where the values span a wide range: on a narrow one, log bars starting at an
    # arbitrary left edge make a 10% difference look like a tenfold one
    log = max(values) > 3 * min(values)
    if log:
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel(
        "held-out generated-action MSE (normalized, DDPM-100; "
        f"{'log' if log else 'linear'} scale, lower is better)"
    )
    ax.tick_params(axis="y", labelsize=7)
    ax.set_title(title + "\ngray: LeRobot's Diffusion (ANN), orange: SDP", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(
    argv: list[str] | None = None,
    run=run_variant,
    variants: list[str] = DEFAULT_VARIANTS,
    tag: str = "ablation",
    check=parse_variant,
):
    """The command line; a probe passes its own ``run(name)``, default ``variants`` and ``tag``,
    and ``check(name)``, which raises ``ValueError`` on a variant it cannot run (None: no check)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset.repo_id", dest="repo_id", default="local/pusht_keypoints")
    parser.add_argument("--dataset.root", dest="root", required=True)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument(
        "--warmup",
        type=int,
        default=DiffusionConfig.scheduler_warmup_steps,
        help="LR warmup steps (default: LeRobot's Diffusion preset, as lerobot-train trains)",
    )
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--down-dims", type=int, nargs="+", default=[64, 128, 256])
    parser.add_argument("--embed", type=int, default=128)
    parser.add_argument("--eval-samples", type=int, default=256)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument(
        "--ema-power",
        type=float,
        default=0.0,
        help="also score an EMA of the weights with this warmup power (Chi et al.: 0.75); 0: none",
    )
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--save", action="store_true", help="save each trained policy (see run_variant)")
    parser.add_argument(
        "--variants",
        nargs="+",
        default=variants,
        help='e.g. "sdp" "ann" "sdp snn_timesteps=2 lif_tau=1.0" (see parse_variant)',
    )
    parser.add_argument("--output", type=Path, default=Path("outputs/ablation"))
    parser.add_argument("--tag", default=tag, help="file stem of the JSON and figure")
    args = parser.parse_args(argv)
    for spec in args.variants if check is not None else ():  # before the data is loaded
        try:
            check(spec)
        except ValueError as e:
            parser.error(str(e))

    meta = LeRobotDatasetMetadata(args.repo_id, root=args.root)
    features = dataset_to_policy_features(meta.features)
    features = {k: f for k, f in features.items() if k in KEYS}
    reference = make_config("sdp", features, args, {})
    train = load_split(meta, reference, list(range(0, 196)), drop_last=reference.drop_n_last_frames)
    held_out = load_split(meta, reference, list(range(196, meta.total_episodes)))
    print(f"{len(train['action'])} training frames, {len(held_out['action'])} held-out frames in memory")
    DATA.update(args=args, features=features, stats=meta.stats, train=train, held_out=held_out)
    with mp.get_context("fork").Pool(args.jobs, maxtasksperchild=1) as pool:
        results = list(tqdm(pool.imap(run, args.variants), total=len(args.variants), desc="variants"))
    args.output.mkdir(parents=True, exist_ok=True)
    setup = {k: v for k, v in vars(args).items() if k not in ("output", "variants")}
    record = {"provenance": provenance(), "setup": setup, "results": results}
    (args.output / f"{args.tag}.json").write_text(json.dumps(record, indent=2, default=str))
    plot(
        results,
        args.output / f"{args.tag}.png",
        f"Push-T, {args.steps} steps, batch {args.batch_size}, U-Net {tuple(args.down_dims)}, seed {args.seed}",
    )
    print(f"wrote {args.output / (args.tag + '.json')} and {args.tag}.png")


if __name__ == "__main__":
    main()
