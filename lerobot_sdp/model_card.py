"""The Hub model card of an SDP checkpoint: LeRobot's card with what an SDP user needs first.

LeRobot's template (``lerobot/templates/lerobot_modelcard_template.md``) gives the inputs and
outputs, the dataset, the training settings and ``lerobot-rollout`` / ``lerobot-train`` commands;
for a type it does not know it says only "This is a **sdp** policy". That line becomes
:data:`SDP_SECTION`: what SDP is, that the plugin must be installed (and what LeRobot prints
without it), the recipe, the energy per action chunk when an ``energy.json`` of
``lerobot-sdp-energy`` lies in the checkpoint folder, and how to evaluate and serve it.
"""

import json
from importlib.resources import files
from pathlib import Path

from huggingface_hub import ModelCard, ModelCardData
from huggingface_hub import constants as hub_constants
from lerobot.policies.pretrained import _build_card_context

LEROBOT_GENERIC_LINE = (
    "This is a **{{ model_name }}** policy trained with [LeRobot](https://github.com/huggingface/lerobot)."
)

SDP_SECTION = """\
A **Spiking Diffusion Policy (SDP)** ([Hou et al., arXiv:2409.11195](https://arxiv.org/abs/2409.11195)): \
Chi et al.'s Diffusion Policy with its 1-D conditional U-Net denoiser made spiking. \
Leaky integrate-and-fire neurons run for {{ sdp.snn_timesteps }} SNN timesteps per denoiser call, \
so most of the denoiser's multiply-accumulates become accumulates of binary spikes.

**Install the plugin first.** SDP is a LeRobot policy plugin, not part of LeRobot:

```bash
pip install lerobot_policy_sdp
```

Without it, `lerobot-eval` / `lerobot-rollout` / `lerobot-record` stop at config parsing with \
`ValueError: Policy type 'sdp' (from config.json of ...) is not registered`. \
With it installed, LeRobot finds it by itself (`--policy.path=...`, `--policy.type=sdp`).

| Recipe | Value |
| --- | --- |
| SNN timesteps T_S | {{ sdp.snn_timesteps }} |
| Membrane thresholds | {{ sdp.thresholds }} |
| Surrogate gradient | `{{ sdp.surrogate }}` |
| U-Net widths (`down_dims`) | `{{ sdp.down_dims }}` |
| Prediction type | `{{ sdp.prediction_type }}` |
| Threshold stagger / norm over time / condition skip | {{ sdp.levers }} |
| Horizon / executed actions / observation steps | {{ sdp.horizon }} / {{ sdp.n_action_steps }} / {{ sdp.n_obs_steps }} |
| Sampler at inference | {{ sdp.sampler }} |
| Float refiner (a hybrid) | {{ sdp.refiner }} |
{% if energy %}
**Energy per action chunk** (`lerobot-sdp-energy`, {{ energy.preset }}, 45 nm arithmetic only, \
{{ energy.steps }} denoising steps, {{ energy.n_samples }} samples): \
SDP {{ energy.snn }} uJ against {{ energy.ann }} uJ for the ANN U-Net of the same widths \
({{ energy.reduction }}% less); mean input firing rate {{ energy.rate }}.
{% endif %}
Evaluate it in simulation ({{ sdp.env_name }}; the policy samples with {{ sdp.sampler }}, as configured):

```bash
lerobot-eval --policy.path={{ policy_repo_id | default("<hf_user>/<policy_repo_id>", true) }} \\
  {{ sdp.env_flags }} \\
  --eval.n_episodes=50 --eval.batch_size=10 --eval.use_async_envs=false
```

Measure its energy with `lerobot-sdp-energy --policy.path=... --output-dir <checkpoint folder>` \
(that `energy.json` goes on this card when it is pushed again). \
Documentation, results and the energy model: the README and `docs/` of \
[lerobot_policy_sdp](https://pypi.org/project/lerobot_policy_sdp/).

{% raw %}```bibtex
@article{hou2024sdp,
  title   = {{SDP}: Spiking Diffusion Policy for Robotic Manipulation with Learnable Channel-Wise Membrane Thresholds},
  author  = {Hou, Zhixing and Gao, Maoxu and Yu, Hang and Yang, Mengyu and Ieong, Chio-In},
  journal = {arXiv preprint arXiv:2409.11195},
  year    = {2024}
}
```{% endraw %}"""


def env_flags(config, env=None) -> tuple[str, str]:
    """The env's name with its install hint, and the ``lerobot-eval`` env flags that fit the
    checkpoint: ``env`` (the training run's ``EnvConfig``; None: Push-T), and the ``obs_type``
    that gives the policy's input features (keypoints, or camera images)."""
    obs_type = "environment_state_agent_pos" if config.env_state_feature is not None else "pixels_agent_pos"
    env_type = getattr(env, "type", None) or "pusht"
    flags = f"--env.type={env_type}"
    if env_type == "robosuite":
        flags += f" --env.task={env.task}"
        name = 'robosuite, `pip install "lerobot_policy_sdp[robosuite]"` and `pip install --no-deps robosuite==1.5.2`'
    else:
        name = f'{"Push-T" if env_type == "pusht" else env_type}, `pip install "lerobot[{env_type}]"`'
    return name, f"{flags} --env.obs_type={obs_type}"


def sdp_context(config, env=None) -> dict:
    """The recipe rows and eval flags of :data:`SDP_SECTION` from an SDP config (and the training
    run's env, where known)."""
    if config.threshold_mode == "lcmt":
        thresholds = f"learnable, channel-wise (LCMT), initial theta {config.threshold_init}"
    else:
        thresholds = f"fixed, {config.threshold_init + config.threshold_offset}"
    on = {True: "on", False: "off"}
    levers = (
        f"{config.threshold_stagger} / {on[bool(config.norm_over_time)]} / {on[bool(config.condition_skip)]}"
    )
    steps = config.num_inference_steps or config.num_train_timesteps
    env_name, flags = env_flags(config, env)
    return {
        "env_name": env_name,
        "env_flags": flags,
        "snn_timesteps": (
            f"{config.snn_timesteps} ({config.low_noise_snn_timesteps} at diffusion timesteps t < {config.low_noise_below})"
            if config.low_noise_snn_timesteps is not None
            else config.snn_timesteps
        ),
        "thresholds": thresholds,
        "surrogate": config.surrogate,
        "down_dims": tuple(config.down_dims),
        "prediction_type": config.prediction_type,
        "levers": levers,
        "horizon": config.horizon,
        "n_action_steps": config.n_action_steps,
        "n_obs_steps": config.n_obs_steps,
        "sampler": f"{config.noise_scheduler_type}, {steps} denoising steps",
        "refiner": (
            f"LeRobot's U-Net `{tuple(config.refiner_down_dims)}` for the last {config.refiner_steps} steps"
            if config.refiner_down_dims is not None and config.refiner_steps
            else "none"
        ),
    }


def energy_context(folder) -> dict | None:
    """The chunk energy of ``<folder>/energy.json`` (``lerobot-sdp-energy``'s), or None without one."""
    path = Path(folder) / "energy.json" if folder is not None else None
    if path is None or not path.is_file():
        return None
    report = json.loads(path.read_text())
    chunk = report["totals"]["per_action_chunk"]
    return {
        "preset": report["preset"],
        "steps": chunk["num_inference_steps"],
        "n_samples": report["n_samples"],
        "snn": f"{chunk['energy_snn_uJ']:.3g}",
        "ann": f"{chunk['energy_ann_uJ']:.3g}",
        "reduction": f"{chunk['reduction_pct']:.1f}",
        "rate": f"{report['totals']['mean_firing_rate']:.3f}",
    }


def make_model_card(
    config,
    dataset_repo_id: str,
    license: str | None,
    tags: list[str] | None,
    cfg=None,
    dataset_meta=None,
    checkpoint_folder=None,
) -> ModelCard:
    """LeRobot's card for an SDP ``config``, with :data:`SDP_SECTION` in place of its generic line;
    the energy comes from ``<checkpoint_folder>/energy.json`` where there is one.

    Checked against the Hub's card validation only when the Hub can be reached: offline
    (``HF_HUB_OFFLINE=1``) the card is still written.
    """
    card_data = ModelCardData(
        license=license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(
            set(tags or []) | {"robotics", "lerobot", "sdp", "spiking-neural-network", "diffusion-policy"}
        ),
        model_name="sdp",
        datasets=dataset_repo_id,
    )
    context = _build_card_context(cfg, dataset_meta, config.input_features, config.output_features)
    context["policy_repo_id"] = getattr(config, "repo_id", None)
    context["sdp"] = sdp_context(config, getattr(cfg, "env", None))
    context["energy"] = energy_context(checkpoint_folder)
    template = (
        files("lerobot.templates").joinpath("lerobot_modelcard_template.md").read_text(encoding="utf-8")
    )
    if LEROBOT_GENERIC_LINE in template:
        template = template.replace(LEROBOT_GENERIC_LINE, SDP_SECTION)
    else:  # another LeRobot template: the section goes first
        template = template.replace("{{card_data}}\n---\n", "{{card_data}}\n---\n\n" + SDP_SECTION + "\n", 1)
    card = ModelCard.from_template(card_data, template_str=template, **context)
    if not hub_constants.HF_HUB_OFFLINE:
        card.validate()
    return card
