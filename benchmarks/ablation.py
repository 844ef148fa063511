"""What makes SDP train: variants trained for a fixed budget on the real Push-T demonstrations.

    python benchmarks/ablation.py --dataset.root ~/data/pusht_keypoints --steps 400 --jobs 2

The converted dataset is read once (LeRobot's ``LeRobotDataset`` with the policy's delta
timestamps, normalized by LeRobot's preprocessor from the dataset statistics) and held in
memory; every variant then trains in its own process with one torch thread, ``--jobs`` at a
time, on episodes 0-195 with the same batches (same seed), and is scored on the held-out
episodes 196-205:

* held-out loss: the policy's own training loss (noise MSE for epsilon prediction) on every
  held-out frame, with fixed noise and timesteps;
* generated-action MSE: DDPM-100 action chunks for ``--eval-samples`` held-out frames against
  the recorded actions, normalized action space, the ``n_action_steps`` executed actions, so
  it compares epsilon and sample prediction and SNN and ANN on one scale;
* the threshold spread, firing rate and the number of parameter tensors whose gradient was
  exactly zero on the last step (frozen blocks);
* with ``--ema-power``, both scores again for an exponential moving average of the weights
  (``ema_*`` keys), tracked beside the trained ones.

The optimizer and LR schedule are the config's own presets (Adam, cosine), with the warmup
scaled to the budget (``--warmup``). Writes ``ablation.json`` and ``ablation.png`` to
``--output``.

The rows in ``benchmarks/results/ablation*.json`` ran before SDP's residual block took Chi et
al.'s FiLM (scale * h + bias instead of (1 + scale) * h + bias, commit ``fd020fd``); rerun on
later code, the same variant names give other numbers. ``architecture_screen.py`` compares the
two block forms.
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
from lerobot.utils.feature_utils import dataset_to_policy_features
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_pre_post_processors
from torch import nn
from tqdm import tqdm

from lerobot_sdp import SpikingDiffusionConfig, SpikingDiffusionPolicy
from lerobot_sdp.configuration_sdp import DEFAULTS_BEFORE_CHANGE
from lerobot_sdp.spiking_unet import SpikingConditionalResidualBlock1d



def _lr(lr: float) -> str:
    return f"{lr:.0e}".replace("e-0", "e-")


def variant(surrogate: str, lr: float, gain: float | None = 0.1, **overrides) -> tuple[str, tuple]:
    """(name, (policy type, config overrides, conv2 GroupNorm init gain)); surrogate "ann" is LeRobot's Diffusion."""
    extras = " ".join(f"{k}={v}" for k, v in overrides.items())
    # epsilon unless a variant says otherwise (SDP's own default is sample): named only when not epsilon
    overrides.setdefault("prediction_type", "epsilon")
    if surrogate == "ann":
        return f"ann lr{_lr(lr)} {extras}".strip(), ("ann", dict(optimizer_lr=lr, **overrides), None)
    name = f"{surrogate} lr{_lr(lr)} gain{gain:g} {extras}".strip()
    return name, ("sdp", dict(surrogate=surrogate, optimizer_lr=lr, **overrides), gain)


VARIANTS = dict(
    [
        variant("ann", 1e-4),
        variant("ann", 1e-3),
        # surrogate shape, with the zero-gain conv2 GroupNorm that SDP shipped before (gain 0)
        variant("rect", 1e-4, 0.0),  # the paper as written, on the old init
        variant("rect", 1e-3, 0.0),
        variant("rect_symmetric", 1e-3, 0.0),
        variant("triangle", 1e-3, 0.0),
        variant("sigmoid", 1e-3, 0.0),
        variant("atan", 1e-3, 0.0),
        # learning rate
        variant("atan", 3e-4, 0.0),
        variant("atan", 3e-3, 0.0),
        # init: conv2's GroupNorm gain (1 is PyTorch's default)
        variant("atan", 1e-3, 0.1),
        variant("atan", 1e-3, 1.0),
        variant("rect", 1e-3, 0.1),
        # thresholds, prediction type, membrane decay
        variant("atan", 1e-3, 0.0, threshold_lr=1e-2),
        variant("atan", 1e-3, 0.0, threshold_lr=1e-4),
        variant("atan", 1e-3, 0.0, threshold_init=0.3),
        variant("atan", 1e-3, 0.0, threshold_mode="fixed"),
        variant("atan", 1e-3, 0.0, prediction_type="sample"),
        variant("atan", 1e-3, 0.0, lif_tau=0.5),
        # on the init SDP shipped until fd020fd (gain 0.1); rect lr1e-4 is configs/sdp_pusht_keypoints_paper.json
        variant("rect", 1e-4),
        variant("rect_symmetric", 1e-3),
        variant("triangle", 1e-3),
        # sample prediction, for SDP and the ANN; LCMT vs fixed threshold; T_S (Table III)
        variant("atan", 1e-3, prediction_type="sample"),
        variant("atan", 3e-3, prediction_type="sample"),
        variant("ann", 1e-3, prediction_type="sample"),
        variant("atan", 1e-3, prediction_type="sample", threshold_mode="fixed"),
        variant("atan", 1e-3, prediction_type="sample", snn_timesteps=1),
        variant("atan", 1e-3, prediction_type="sample", snn_timesteps=2),
        variant("atan", 1e-3, prediction_type="sample", snn_timesteps=8),
        # spike code precision: a static input x below threshold charges u towards x / (1 - tau),
        # so with tau 0.25 only x in [0.75 theta, theta) fires at some steps and not at others:
        # nearly one bit per channel, whatever T_S. With tau = 1 (no leak) the spike count grades
        # x over [theta / T_S, theta). The soft-reset rows of ablation_spike_code.json ran on
        # commit 7d41f39 (lif_reset, not kept).
        variant("sigmoid", 1e-3, prediction_type="sample"),
        variant("atan", 1e-3, prediction_type="sample", surrogate_alpha=1.0),
        variant("atan", 1e-3, prediction_type="sample", lif_tau=0.5),
        variant("atan", 1e-3, prediction_type="sample", lif_tau=1.0),
        # this release's block (conv2 GroupNorm at PyTorch's gain 1). The detach_reset and
        # norm_over_time rows of ablation_detach_reset.json / ablation_norm_over_time.json ran on
        # commits d6ad32a / 5961367 (not kept).
        variant("atan", 1e-3, 1.0, prediction_type="sample"),
        variant("atan", 1e-3, 1.0, prediction_type="sample", lif_tau=1.0),
        variant("atan", 3e-3, 1.0, prediction_type="sample"),
        variant("atan", 1e-3, 1.0, prediction_type="sample", threshold_stagger=0.5),
        variant("atan", 1e-3, 1.0, prediction_type="sample", threshold_stagger=1.0),
        variant("atan", 1e-3, 1.0, prediction_type="sample", threshold_stagger=2.0),
        variant("atan", 1e-3, 1.0, prediction_type="sample", threshold_stagger=0.5, norm_over_time=True),
        variant("atan", 1e-3, 1.0, prediction_type="sample", threshold_stagger=2.0, norm_over_time=True),
        variant("atan", 1e-3, 1.0, prediction_type="sample", threshold_stagger=0.5, norm_over_time=True, lif_tau=0.0),
        variant("atan", 1e-3, 1.0, prediction_type="sample", threshold_stagger=0.5, norm_over_time=True, lif_tau=1.0),
    ]
)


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
    if kind == "ann":  # LeRobot's Diffusion with SDP's normalization (ENV included), as the recipes
        mapping = {k: NormalizationMode.MIN_MAX for k in ("STATE", "ENV", "ACTION")}
        return DiffusionConfig(**common, normalization_mapping={"VISUAL": NormalizationMode.MEAN_STD, **mapping},
                               **overrides)
    # the variants were named against the defaults before these were turned on
    return SpikingDiffusionConfig(**common, **{**DEFAULTS_BEFORE_CHANGE, **overrides})


def load_split(meta: LeRobotDatasetMetadata, config, episodes: list[int]) -> dict[str, torch.Tensor]:
    """Every frame of ``episodes`` with its observation/action windows, normalized, in memory."""
    dataset = LeRobotDataset(meta.repo_id, root=meta.root, episodes=episodes,
                             delta_timestamps=resolve_delta_timestamps(config, meta))
    preprocessor, _ = make_pre_post_processors(config, dataset_stats=meta.stats)
    keys = [*config.input_features, "action", "action_is_pad"]
    parts = {k: [] for k in keys}
    loader = torch.utils.data.DataLoader(dataset, batch_size=512, num_workers=2)
    for batch in tqdm(loader, desc=f"loading episodes {episodes[0]}-{episodes[-1]}"):
        batch = preprocessor(batch)
        for k in keys:
            parts[k].append(batch[k])
    return {k: torch.cat(v) for k, v in parts.items()}


DATA = {}  # filled before the worker processes fork, so they share it instead of receiving copies


def run_variant(name: str):
    kind, overrides, gain = VARIANTS[name]
    args, features, train, held_out = DATA["args"], DATA["features"], DATA["train"], DATA["held_out"]
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    config = make_config(kind, features, args, overrides)
    policy = (SpikingDiffusionPolicy if kind == "sdp" else DiffusionPolicy)(config)
    if gain is not None:
        for block in policy.modules():
            if isinstance(block, SpikingConditionalResidualBlock1d):
                nn.init.constant_(block.norm2.weight, gain)
    optimizer_config = config.get_optimizer_preset()
    optimizer = optimizer_config.build(policy.get_optim_params())
    scheduler = config.get_scheduler_preset().build(optimizer, args.steps)
    data_gen = torch.Generator().manual_seed(args.seed)
    n_train = len(train["action"])
    # Chi et al.'s EMA (their EMAModel's warmup: decay 1 - (1 + step)^-power, at most 0.9999)
    ema = (EMAModel(policy.parameters(), decay=0.9999, use_ema_warmup=True, power=args.ema_power)
           if args.ema_power else None)
    curve, start = [], time.perf_counter()
    policy.train()
    for step in range(1, args.steps + 1):
        idx = torch.randint(n_train, (args.batch_size,), generator=data_gen)
        loss, _ = policy.forward({k: v[idx] for k, v in train.items()})
        optimizer.zero_grad()
        loss.backward()
        if step == args.steps:  # one scan at the end, not a device sync per parameter every step
            zero_grad_tensors = [n for n, p in policy.named_parameters() if p.grad is not None and not p.grad.any()]
        nn.utils.clip_grad_norm_(policy.parameters(), optimizer_config.grad_clip_norm)
        optimizer.step()
        scheduler.step()
        if ema is not None:
            ema.step(policy.parameters())
        if step % 50 == 0 or step == args.steps:
            curve.append({"step": step, "loss": loss.item()})
    train_s = time.perf_counter() - start
    result = {
        "name": name, "policy": kind, "overrides": overrides, "conv2_norm_gain": gain,
        "train_s": train_s, "final_train_loss": curve[-1]["loss"], "curve": curve,
        "zero_grad_tensors_last_step": len(zero_grad_tensors),
        "zero_grad_examples": zero_grad_tensors[:8],
    }
    if kind == "sdp":
        result.update(policy.spiking_diagnostics())
    result.update(score(policy, config, held_out, args))
    if ema is not None:  # the averaged weights, scored the same way
        ema.copy_to(policy.parameters())
        result.update({f"ema_{k}": v for k, v in score(policy, config, held_out, args).items()})
    print(f"{name:<26} held-out loss {result['held_out_loss']:.4f}  action MSE {result['action_mse']:.4f}  "
          f"train {train_s:.0f} s  zero-grad tensors {len(zero_grad_tensors)}"
          + (f"  EMA: {result['ema_held_out_loss']:.4f} / {result['ema_action_mse']:.4f}" if ema else ""), flush=True)
    return result


def score(policy, config, held_out: dict, args) -> dict:
    """Held-out loss on every held-out frame and generated-action MSE on ``--eval-samples`` of them."""
    policy.eval()
    result = {}
    with torch.no_grad():
        torch.manual_seed(args.seed + 1)
        n, total = len(held_out["action"]), 0.0
        for i in range(0, n, 256):
            chunk = {k: v[i:i + 256] for k, v in held_out.items()}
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
    ax.set_xlabel("held-out generated-action MSE (normalized, DDPM-100; "
                  f"{'log' if log else 'linear'} scale, lower is better)")
    ax.tick_params(axis="y", labelsize=7)
    ax.set_title(title + "\ngray: LeRobot's Diffusion (ANN), orange: SDP", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset.repo_id", dest="repo_id", default="local/pusht_keypoints")
    parser.add_argument("--dataset.root", dest="root", required=True)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--down-dims", type=int, nargs="+", default=[64, 128, 256])
    parser.add_argument("--embed", type=int, default=128)
    parser.add_argument("--eval-samples", type=int, default=256)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--ema-power", type=float, default=0.0,
                        help="also score an EMA of the weights with this warmup power (Chi et al.: 0.75); 0: none")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), help="names from VARIANTS")
    parser.add_argument("--output", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--tag", default="ablation", help="file stem of the JSON and figure")
    args = parser.parse_args()
    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; known: {list(VARIANTS)}")

    meta = LeRobotDatasetMetadata(args.repo_id, root=args.root)
    features = dataset_to_policy_features(meta.features)
    features = {k: f for k, f in features.items() if k in ("observation.state", "observation.environment_state", "action")}
    reference = make_config("sdp", features, args, {})
    train = load_split(meta, reference, list(range(0, 196)))
    held_out = load_split(meta, reference, list(range(196, meta.total_episodes)))
    print(f"{len(train['action'])} training frames, {len(held_out['action'])} held-out frames in memory")
    DATA.update(args=args, features=features, train=train, held_out=held_out)
    with mp.get_context("fork").Pool(args.jobs, maxtasksperchild=1) as pool:
        results = list(tqdm(pool.imap(run_variant, args.variants), total=len(args.variants), desc="variants"))
    args.output.mkdir(parents=True, exist_ok=True)
    setup = {k: v for k, v in vars(args).items() if k not in ("output", "variants")}
    (args.output / f"{args.tag}.json").write_text(json.dumps({"setup": setup, "results": results}, indent=2, default=str))
    plot(results, args.output / f"{args.tag}.png",
         f"Push-T, {args.steps} steps, batch {args.batch_size}, U-Net {tuple(args.down_dims)}, seed {args.seed}")
    print(f"wrote {args.output / (args.tag + '.json')} and {args.tag}.png")


if __name__ == "__main__":
    main()
