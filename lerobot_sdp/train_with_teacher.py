"""``lerobot-sdp-train-with-teacher``: SDP's best measured recipe, and the ANN it is measured against, in one command.

    lerobot-sdp-train-with-teacher --dataset.repo_id=local/pusht_keypoints \\
        --dataset.root=outputs/data/pusht_keypoints --output_dir=outputs/recipe

Five stages, each a LeRobot tool or this package's, each skipped when its result is already there:

1. ``lerobot-train`` the ANN: LeRobot's ``diffusion`` policy with SDP's recipe (``--config_path``)
   for every field the two share, so it fits as SDP's teacher and warm start; then the same ANN
   at ``--refiner_down_dims`` (default ``half``: half of each of the ANN's widths), ``refiner/``;
2. ``lerobot-train`` SDP from the ANN's weights (``init_from``), with the ANN as its teacher
   (``teacher_path``), a spike budget (``spike_rate_weight``, ``spike_rate_target``), and the
   narrower ANN as its float refiner for the last ``refiner_steps`` (2) denoising steps
   (``refiner_path``): a hybrid. ``--refiner_down_dims=none`` trains SDP alone, a pure SNN;
3. ``lerobot-eval`` both, with their own sampler (by default DDIM-10 for the ANN, DDIM-4 for SDP);
4. ``lerobot-sdp-energy`` on SDP, which also prices the ANN U-Net of the same widths (at the
   ANN's own sampler in the comparison);
5. one comparison table (``comparison.md``, ``comparison.json``) and figure (``comparison.png``).

Interrupted, the same command resumes: a training run from its last checkpoint, an evaluation or
energy report from the start. ``--budget`` picks the training budget (``cpu``: the results' 3000
steps at U-Net (64, 128, 256), batch 64, one data-loader worker and one torch thread; ``quick``:
the same for 300 steps; ``paper``: the recipe's own, 200k steps at (256, 512, 1024), batch 256). Other flags go to the tools: ``--env.*`` to training and evaluation,
``--eval.*`` to ``lerobot-eval``, ``--sdp.<field>`` / ``--ann.<field>`` to one policy's
``--policy.<field>``, and anything else to both ``lerobot-train`` runs (e.g. ``--steps=1000``).
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import fields
from pathlib import Path

from lerobot_sdp.provenance import provenance

# The measured recipe (docs/frontier.md): the full-width ANN as warm start and teacher, and a
# spike budget that costs nothing measurable at 3000 steps. SDP samples with 4 DDIM steps: over
# three training seeds at 3000 and at 10,000 steps its hybrid scores as at 10 within the seeds'
# spread, at 68-72% of the energy (docs/steps_frontier.md); the ANN keeps the recipe's 10. A
# field the user names for both runs (``--policy.<field>``) is theirs, not the recipe's.
SDP_RECIPE = {
    "teacher_weight": 1.0,
    "spike_rate_weight": 0.5,
    "spike_rate_target": 0.13,
    "num_inference_steps": 4,
}

# cpu and quick run one data-loader worker beside one torch thread: on 2 cores, two threads and
# the worker run slower (the results' training scripts do the same)
BUDGETS = {
    "quick": {
        "steps": 300,
        "episodes": 20,
        "down_dims": "[64,128,256]",
        "embed": 128,
        "batch": 64,
        "cpu": True,
    },
    "cpu": {
        "steps": 3000,
        "episodes": 50,
        "down_dims": "[64,128,256]",
        "embed": 128,
        "batch": 64,
        "cpu": True,
    },
    "paper": {"steps": None, "episodes": 50, "down_dims": None, "embed": None, "batch": None, "cpu": False},
}
DEFAULT_CONFIG = "configs/sdp_pusht_keypoints.json"
POLICIES = ("ann", "sdp")


def find_default_config() -> Path | None:
    """The Push-T SDP recipe in the working directory, or in the checkout this package runs from."""
    for base in (Path.cwd(), Path(__file__).resolve().parents[1]):
        if (base / DEFAULT_CONFIG).is_file():
            return base / DEFAULT_CONFIG
    return None


def ann_recipe(sdp_recipe: dict) -> dict:
    """The train config of the matched ANN: SDP's, with ``policy.type`` ``diffusion``, the fields
    LeRobot's ``DiffusionConfig`` does not have left out, and SDP's value written out for every
    shared field the recipe leaves to the default where the two classes' defaults differ (the
    learning rate, the normalization of ``ENV``, the ImageNet backbone, the sampler)."""
    from draccus import encode
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_sdp.configuration_sdp import SpikingDiffusionConfig

    shared = {f.name for f in fields(DiffusionConfig) if f.init}
    recipe = json.loads(json.dumps(sdp_recipe))
    policy = {k: v for k, v in recipe["policy"].items() if k in shared}
    sdp_defaults, ann_defaults = SpikingDiffusionConfig(), DiffusionConfig()
    for name in sorted(shared - set(policy)):
        if getattr(sdp_defaults, name) != getattr(ann_defaults, name):
            policy[name] = encode(getattr(sdp_defaults, name))
    recipe["policy"] = {"type": "diffusion", **policy}
    recipe["job_name"] = f"{recipe.get('job_name', 'sdp')}_ann"
    return recipe


def refiner_widths(widths: str, ann: Path) -> str:
    """The refiner's ``down_dims`` as a flag value: ``widths`` itself, or for ``half`` half of
    each of the trained ANN's (``ann``, SDP's warm start: SDP's own widths)."""
    if widths != "half":
        return widths
    config = json.loads((ann / "config.json").read_text())
    half = [d // 2 for d in config["down_dims"]]
    if any(d % 2 or d // 2 % config["n_groups"] for d in config["down_dims"]):
        raise ValueError(
            f"--refiner_down_dims=half: half of the ANN's down_dims {config['down_dims']} is {half}, which "
            f"`n_groups`={config['n_groups']} does not divide; name the widths, e.g. --refiner_down_dims=[32,64,128]"
        )
    return json.dumps(half).replace(" ", "")


def sdp_recipe_flags(routes: dict[str, list[str]]) -> list[str]:
    """:data:`SDP_RECIPE` as SDP's ``--policy.*`` flags, less the fields ``routes`` name for
    SDP's run (``--policy.<field>`` for both runs or ``--sdp.<field>``)."""
    named = {flag.split("=", 1)[0] for flag in routes["train"] + routes["sdp"]}
    return [f"--policy.{k}={v}" for k, v in SDP_RECIPE.items() if f"--policy.{k}" not in named]


def ann_chunk_uJ(energy: dict, steps: int) -> float:
    """The same-width ANN's energy per chunk at its own ``steps`` denoising steps, at the report's
    pricing, from SDP's energy report (``energy.json``), which prices it at SDP's steps."""
    ann = energy["whole_policy_per_chunk_uJ"][energy["preset"]]["ANN"]
    sdp_steps = energy["totals"]["per_action_chunk"]["num_inference_steps"]
    return ann["total"] + ann["denoiser"] * (steps / sdp_steps - 1)


def route_flags(extra: list[str]) -> dict[str, list[str]]:
    """Pass-through flags by destination: ``train`` (both runs), ``ann`` / ``sdp`` (one run, as
    ``--policy.*``) and ``eval`` (``lerobot-eval``); ``--env.*`` goes to training and evaluation."""
    routes = {"train": [], "ann": [], "sdp": [], "eval": []}
    for flag in extra:
        if not flag.startswith("--") or "=" not in flag:
            raise ValueError(f"{flag!r}: pass-through flags take the form --name=value")
        name = flag[2:].split("=", 1)[0]
        if name.startswith(("sdp.", "ann.")):
            routes[name[:3]].append("--policy." + flag[6:])
        elif name.startswith("eval."):
            routes["eval"].append(flag)
        elif name.startswith("env."):
            routes["train"].append(flag)
            routes["eval"].append(flag)
        else:
            routes["train"].append(flag)
    return routes


def run_tool(command: list[str], log: Path, one_thread: bool = False) -> None:
    """Run a tool with its output shown live (progress bars included) and kept in ``log``;
    ``one_thread``: one torch thread, unless ``OMP_NUM_THREADS`` says otherwise."""
    env = {**os.environ, "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1")}
    if one_thread:
        env.setdefault("OMP_NUM_THREADS", "1")
    with open(log, "ab") as keep:
        keep.write(("\n$ " + " ".join(command) + "\n").encode())
        proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
        while chunk := proc.stdout.read1(4096):
            sys.stdout.buffer.write(chunk)
            sys.stdout.flush()
            keep.write(chunk)
            keep.flush()
        if proc.wait():
            raise RuntimeError(f"{command[0]} failed (exit {proc.returncode}); its output is in {log}")


def tool(name: str) -> str:
    """The LeRobot or SDP command beside this Python (the same environment), else on PATH."""
    here = Path(sys.executable).parent / name
    return str(here) if here.exists() else name


def finished_checkpoint(run: Path) -> Path | None:
    """``run``'s last checkpoint if its training reached its ``steps``, else None."""
    last = run / "checkpoints" / "last" / "pretrained_model"
    config = last / "train_config.json"
    if not config.is_file():
        return None
    steps = json.loads(config.read_text())["steps"]
    return last if int(last.parent.resolve().name) >= steps else None


class Recipe:
    """The stages over one output folder: ``train``, ``evaluate`` and ``energy`` each skip what is done."""

    def __init__(self, args, routes: dict[str, list[str]]):
        self.args, self.routes, self.out = args, routes, Path(args.output_dir)
        self.times = self._load_times()

    def _load_times(self) -> dict:
        path = self.out / "wall_times.json"
        return json.loads(path.read_text()) if path.is_file() else {}

    def _timed(self, name: str, fn) -> None:
        start = time.perf_counter()
        fn()
        self.times[name] = round(self.times.get(name, 0.0) + time.perf_counter() - start, 1)
        (self.out / "wall_times.json").write_text(json.dumps(self.times, indent=2))

    def dataset_flags(self) -> list[str]:
        return [
            f"--dataset.repo_id={self.args.repo_id}",
            *([f"--dataset.root={self.args.root}"] if self.args.root else []),
        ]

    def budget_flags(self) -> list[str]:
        b = BUDGETS[self.args.budget]
        flags = []
        if b["steps"] is not None:
            flags += [f"--steps={b['steps']}", f"--save_freq={max(b['steps'] // 4, 1)}"]
        if b["down_dims"] is not None:
            flags += [
                f"--policy.down_dims={b['down_dims']}",
                f"--policy.diffusion_step_embed_dim={b['embed']}",
            ]
        if b["batch"] is not None:
            flags.append(f"--batch_size={b['batch']}")
        if b["cpu"]:
            flags.append("--num_workers=1")
        return flags

    def run(self, command: list[str], log: str, name: str) -> None:
        one_thread = BUDGETS[self.args.budget]["cpu"]
        self._timed(name, lambda: run_tool(command, self.out / log, one_thread))

    def train(self, policy: str, config: Path, extra: list[str], step: str) -> None:
        run = self.out / policy
        if finished_checkpoint(run) is not None:
            print(f"{step} {policy}: trained, {run} (skipped)", flush=True)
            return
        resume = run / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
        if resume.is_file():
            print(
                f"{step} {policy}: resuming lerobot-train from {resume.parent.parent.resolve().name}",
                flush=True,
            )
            command = [tool("lerobot-train"), f"--config_path={resume}", "--resume=true"]
        else:
            if run.exists():  # started, never checkpointed: lerobot-train refuses an existing folder
                shutil.rmtree(run)
            print(f"{step} {policy}: lerobot-train -> {run}", flush=True)
            command = [
                tool("lerobot-train"),
                f"--config_path={config}",
                *self.dataset_flags(),
                "--env_eval_freq=0",
                "--policy.push_to_hub=false",
                f"--seed={self.args.seed}",
                *self.budget_flags(),
                *self.routes["train"],
                *extra,
                f"--output_dir={run}",
            ]
        self.run(command, f"{policy}.log", f"train_{policy}")

    def evaluate(self, policy: str, step: str) -> None:
        out = self.out / f"{policy}.eval"
        if (out / "eval_info.json").is_file():
            print(f"{step} {policy}: evaluated, {out} (skipped)", flush=True)
            return
        if out.exists():
            shutil.rmtree(out)
        episodes = self.args.eval_episodes or BUDGETS[self.args.budget]["episodes"]
        checkpoint = finished_checkpoint(self.out / policy)
        print(f"{step} {policy}: lerobot-eval on {episodes} episodes -> {out}", flush=True)
        command = [
            tool("lerobot-eval"),
            f"--policy.path={checkpoint}",
            *self.env_flags(),
            f"--eval.n_episodes={episodes}",
            f"--eval.batch_size={min(episodes, 50)}",
            "--eval.use_async_envs=false",
            f"--seed={self.args.eval_seed}",
            *self.routes["eval"],
            f"--output_dir={out}",
        ]
        self.run(command, f"{policy}.eval.log", f"eval_{policy}")

    def env_flags(self) -> list[str]:
        """The training recipe's env, unless the pass-through flags name one."""
        if any(f.startswith("--env.type=") for f in self.routes["eval"]):
            return []
        env = json.loads(Path(self.args.config_path).read_text()).get("env") or {"type": "pusht"}
        return [f"--env.{key}={value}" for key, value in env.items()]

    def energy(self, step: str) -> None:
        out = self.out / "sdp.energy"
        if (out / "energy.json").is_file():
            print(f"{step} energy: measured, {out} (skipped)", flush=True)
            return
        print(f"{step} energy: lerobot-sdp-energy -> {out}", flush=True)
        command = [
            tool("lerobot-sdp-energy"),
            f"--policy.path={finished_checkpoint(self.out / 'sdp')}",
            *self.dataset_flags(),
            "--n-batches=2",
            f"--output-dir={out}",
        ]
        self.run(command, "energy.log", "energy")


def compare(out: Path) -> dict:
    """The comparison of the two policies from the stages' files, written as JSON, Markdown and a figure."""
    energy = json.loads((out / "sdp.energy" / "energy.json").read_text())
    chunk = energy["totals"]["per_action_chunk"]
    times = json.loads((out / "wall_times.json").read_text())
    rows = {}
    for policy in POLICIES:
        overall = json.loads((out / f"{policy}.eval" / "eval_info.json").read_text())["overall"]
        config = json.loads((finished_checkpoint(out / policy) / "config.json").read_text())
        steps = config.get("num_inference_steps") or config["num_train_timesteps"]
        rows[policy] = {
            "coverage": overall["avg_max_reward"],
            "success_pct": overall["pc_success"],
            "n_episodes": overall["n_episodes"],
            "sampler": f"{config['noise_scheduler_type']}-{steps}",
            "down_dims": config["down_dims"],
            "energy_per_chunk_uJ": chunk["energy_snn_uJ"] if policy == "sdp" else ann_chunk_uJ(energy, steps),
            "train_s": times.get(f"train_{policy}"),
        }
    result = {
        "policies": rows,
        "energy_preset": energy["preset"],
        "energy_reduction_pct": 100
        * (1 - rows["sdp"]["energy_per_chunk_uJ"] / rows["ann"]["energy_per_chunk_uJ"]),
        "coverage_ratio": rows["sdp"]["coverage"] / rows["ann"]["coverage"]
        if rows["ann"]["coverage"]
        else None,
        "wall_times_s": times,
        "provenance": provenance(),
    }
    (out / "comparison.json").write_text(json.dumps(result, indent=2))
    names = {"ann": "ANN (LeRobot `diffusion`)", "sdp": "SDP (warm start, ANN teacher, spike budget)"}
    sdp_config = json.loads((finished_checkpoint(out / "sdp") / "config.json").read_text())
    if sdp_config.get("refiner_down_dims") and sdp_config.get("refiner_steps"):
        names["sdp"] += (
            f" + ANN {tuple(sdp_config['refiner_down_dims'])} for the last {sdp_config['refiner_steps']} steps"
        )
    lines = [
        f"| policy | U-Net | sampler | coverage | success | energy / chunk ({energy['preset']}) | training |",
        "|---|---|---|---|---|---|---|",
    ]
    for policy, row in rows.items():
        train = f"{row['train_s'] / 60:.0f} min" if row["train_s"] else "-"
        lines.append(
            f"| {names[policy]} | {tuple(row['down_dims'])} | {row['sampler']} | {row['coverage']:.3f} | "
            f"{row['success_pct']:.0f}% | {row['energy_per_chunk_uJ']:.1f} uJ | {train} |"
        )
    lines.append(
        f"\n{rows['sdp']['n_episodes']} episodes each. SDP: {result['coverage_ratio']:.2f}x the ANN's coverage "
        f"at {result['energy_reduction_pct']:.1f}% less energy per chunk, each at its own sampler "
        "(arithmetic only, 45 nm).\n"
    )
    (out / "comparison.md").write_text("\n".join(lines))
    plot_comparison(rows, energy["preset"], out / "comparison.png")
    return result


def plot_comparison(rows: dict, preset: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (scores, joules) = plt.subplots(1, 2, figsize=(8, 3.2), gridspec_kw={"width_ratios": [2, 1]})
    colors = {"ann": "tab:gray", "sdp": "tab:orange"}
    for i, metric in enumerate(("coverage", "success_pct")):
        for j, policy in enumerate(POLICIES):
            value = rows[policy][metric] / (100 if metric == "success_pct" else 1)
            bar = scores.bar(
                i + (j - 0.5) * 0.38,
                value,
                0.36,
                color=colors[policy],
                label=policy.upper() if i == 0 else None,
            )
            scores.bar_label(bar, fmt="%.2f")
    scores.set_xticks([0, 1], ["coverage", "success rate"])
    scores.set_ylim(0, 1.1)
    scores.legend(loc="upper right")
    scores.set_title(f"closed loop, {rows['sdp']['n_episodes']} episodes each")
    for j, policy in enumerate(POLICIES):
        bar = joules.bar(j, rows[policy]["energy_per_chunk_uJ"], 0.6, color=colors[policy])
        joules.bar_label(bar, fmt="%.1f")
    joules.set_xticks([0, 1], [p.upper() for p in POLICIES])
    joules.set_ylim(0, 1.15 * max(row["energy_per_chunk_uJ"] for row in rows.values()))
    joules.set_ylabel(f"uJ per action chunk ({preset})")
    joules.set_title("denoiser energy")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def parse_args(argv: list[str] | None):
    parser = argparse.ArgumentParser(
        prog="lerobot-sdp-train-with-teacher",
        description=__doc__.split("\n\n")[0],
        epilog="Unknown --name=value flags pass through to the tools (see the module docstring).",
    )
    parser.add_argument("--dataset.repo_id", dest="repo_id", required=True)
    parser.add_argument("--dataset.root", dest="root", default=None, help="a local LeRobotDataset folder")
    parser.add_argument("--output_dir", default="outputs/train_with_teacher")
    parser.add_argument(
        "--config_path", default=None, help=f"SDP's lerobot-train recipe (default: {DEFAULT_CONFIG})"
    )
    parser.add_argument("--budget", default="cpu", choices=sorted(BUDGETS))
    parser.add_argument("--seed", type=int, default=1000, help="training seed of both policies")
    parser.add_argument("--eval_seed", type=int, default=1000, help="lerobot-eval's env seed")
    parser.add_argument("--eval_episodes", type=int, default=None, help="default: the budget's (cpu: 50)")
    parser.add_argument(
        "--refiner_down_dims",
        default="half",
        help="the widths of the ANN trained as SDP's float refiner for its last denoising steps: "
        "'half' (default) halves the ANN's, [32,64,128] names them, 'none' trains SDP alone (a pure SNN)",
    )
    args, extra = parser.parse_known_args(argv)
    if args.refiner_down_dims == "none":
        args.refiner_down_dims = None
    elif args.refiner_down_dims != "half":
        try:
            dims = json.loads(args.refiner_down_dims)
        except ValueError:
            dims = None
        if not (isinstance(dims, list) and dims and all(type(d) is int and d > 0 for d in dims)):
            parser.error(
                f"--refiner_down_dims {args.refiner_down_dims}: give the widths as [32,64,128], or half, or none"
            )
        args.refiner_down_dims = json.dumps(dims).replace(" ", "")
    if args.config_path is None:
        found = find_default_config()
        if found is None:
            parser.error(
                f"no {DEFAULT_CONFIG} here or beside the package; pass --config_path=<SDP recipe JSON>"
            )
        args.config_path = str(found)
    if not Path(args.config_path).is_file():
        parser.error(f"--config_path {args.config_path}: no such file")
    if args.root is not None and not (Path(args.root) / "meta" / "info.json").is_file():
        parser.error(
            f"--dataset.root {args.root}: no LeRobotDataset there (no meta/info.json). Convert the Push-T "
            "demonstrations first: lerobot-sdp-convert-pusht <pusht_cchi_v7_replay.zarr> --root <folder>"
        )
    if args.eval_episodes is not None and args.eval_episodes < 1:
        parser.error(f"--eval_episodes must be >= 1, got {args.eval_episodes}")
    try:
        routes = route_flags(extra)
    except ValueError as e:
        parser.error(str(e))
    return args, routes


def main(argv: list[str] | None = None) -> None:
    try:
        run(argv)
    except (RuntimeError, ValueError) as e:  # a tool failed, or a recipe does not fit: its own message
        raise SystemExit(f"error: {e}") from e


def run(argv: list[str] | None = None) -> dict:
    """The five stages; the comparison's contents."""
    args, routes = parse_args(argv)
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    sdp = json.loads(Path(args.config_path).read_text())
    if sdp.get("policy", {}).get("type") != "sdp":
        raise ValueError(f"--config_path {args.config_path}: policy.type must be 'sdp' (SDP's recipe)")
    (out / "ann_recipe.json").write_text(json.dumps(ann_recipe(sdp), indent=4))
    recipe = Recipe(args, routes)
    recipe.train("ann", out / "ann_recipe.json", routes["ann"], "[1/5]")
    ann = finished_checkpoint(out / "ann")
    sdp_flags = sdp_recipe_flags(routes)
    sdp_flags += [f"--policy.init_from={ann}", f"--policy.teacher_path={ann}"]
    begun = out / "sdp" / "checkpoints" / "last" / "pretrained_model" / "config.json"
    if (
        args.refiner_down_dims is not None
        and begun.is_file()
        and not json.loads(begun.read_text()).get("refiner_path")
    ):
        print(f"[1/5] refiner: none, SDP began without one and resumes so ({begun.parent})", flush=True)
    elif args.refiner_down_dims is not None:
        widths = [*routes["ann"], f"--policy.down_dims={refiner_widths(args.refiner_down_dims, ann)}"]
        recipe.train("refiner", out / "ann_recipe.json", widths, "[1/5]")
        sdp_flags.append(f"--policy.refiner_path={finished_checkpoint(out / 'refiner')}")
    sdp_flags += routes["sdp"]
    recipe.train("sdp", Path(args.config_path), sdp_flags, "[2/5]")
    for policy in POLICIES:
        recipe.evaluate(policy, "[3/5]")
    recipe.energy("[4/5]")
    result = compare(out)
    print(f"[5/5] comparison: {out / 'comparison.md'}, {out / 'comparison.png'}\n")
    print((out / "comparison.md").read_text())
    return result


if __name__ == "__main__":
    main()
