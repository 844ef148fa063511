"""SDP as a LeRobot policy: LeRobot's Diffusion Policy with the spiking U-Net as its denoiser.

Everything but the denoiser is LeRobot's ``DiffusionPolicy``: observation encoders, DDPM /
DDIM noise scheduler, loss, sampling loop, observation and action queues. What SDP adds:

* ``diffusion.unet`` is a :class:`~lerobot_sdp.spiking_unet.SpikingConditionalUnet1d`;
* ``forward`` also returns spiking diagnostics (mean firing rate; the range and the
  per-layer spread of the LIF thresholds), which ``lerobot-train`` logs next to the loss, and
  adds the spike budget (``spike_rate_weight``) and the ANN teacher's term
  (``teacher_path``, :mod:`lerobot_sdp.teacher`) to the loss;
* a new policy may start from an ANN checkpoint's weights (``init_from``);
* a hybrid: a frozen float U-Net from an ANN checkpoint (``refiner_path``, any width) may denoise
  the last ``refiner_steps`` steps of every chunk, where the noise is low (``diffusion.refiner``,
  saved in the checkpoint);
* ``get_optim_params`` puts the LCMT parameters in their own optimizer group
  (``threshold_lr``, no weight decay);
* observations that are missing, empty, of the wrong shape or dtype, or hold NaN or inf, and
  non-finite generated actions, raise naming the key instead of reaching a robot; raw values
  are accepted, as by LeRobot's ``diffusion`` (normalizing is the preprocessor's work);
* ``from_pretrained`` refuses checkpoints that are not ``"sdp"``, unreadable (truncated)
  weight files, weights that do not fit the configured architecture, naming the file
  and the missing, unexpected or mis-shaped keys (LeRobot's own loader is ``strict=False``
  and would run half-loaded), and a saved normalizer without a feature's statistics.
"""

import json
from contextvars import ContextVar
from pathlib import Path

import torch
from huggingface_hub import ModelCard
from huggingface_hub.errors import HFValidationError
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_IMAGES
from lerobot.utils.device_utils import resolve_safetensors_device
from safetensors import SafetensorError
from safetensors.torch import load_model as load_model_as_safetensor
from torch import Tensor, nn

from lerobot_sdp.configuration_sdp import SpikingDiffusionConfig
from lerobot_sdp.model_card import make_model_card
from lerobot_sdp.processor_sdp import check_saved_normalizer
from lerobot_sdp.spiking import LIFNode
from lerobot_sdp.spiking_resnet import SPIKING_BACKBONES, SpikingResNet18
from lerobot_sdp.spiking_unet import SpikingConditionalUnet1d
from lerobot_sdp.teacher import build_refiner, load_refiner, load_teacher, warm_start

# Set while from_pretrained builds the policy: the checkpoint's weights replace any warm start.
_LOADING_CHECKPOINT = ContextVar("sdp_loading_checkpoint", default=False)


class RefinedDenoiser(nn.Module):
    """The denoiser of a hybrid chunk: the refiner at the diffusion timesteps in ``refined``, the
    spiking U-Net at the others. Installed as ``diffusion.unet`` while one chunk is sampled."""

    def __init__(self, unet: nn.Module, refiner: nn.Module, refined: set[int]):
        super().__init__()
        self.unet, self.refiner, self.refined = unet, refiner, refined

    def forward(self, x: Tensor, timestep: Tensor, global_cond: Tensor | None = None) -> Tensor:
        # LeRobot's sampling loop gives every chunk of the batch the same timestep
        denoiser = self.refiner if int(timestep.flatten()[0]) in self.refined else self.unet
        return denoiser(x, timestep, global_cond=global_cond)


class SpikingDiffusionPolicy(DiffusionPolicy):
    """Spiking Diffusion Policy (Hou et al.): Diffusion Policy with a spiking LIF/LCMT U-Net.

    Use it as any LeRobot policy (``lerobot-train --policy.type=sdp``,
    ``lerobot-eval --policy.path=...``, ``SpikingDiffusionPolicy.from_pretrained(...)``).
    ``select_action`` behaves exactly as ``DiffusionPolicy.select_action`` (see its
    docstring for the observation/action timing table); each denoising step runs the
    spiking U-Net for ``config.snn_timesteps`` SNN timesteps.
    """

    config_class = SpikingDiffusionConfig
    name = "sdp"

    def __init__(self, config: SpikingDiffusionConfig, **kwargs):
        if not isinstance(config, SpikingDiffusionConfig):
            raise ValueError(
                f"SpikingDiffusionPolicy needs a config of type 'sdp', got type "
                f"{getattr(config, 'type', type(config).__name__)!r} ({type(config).__name__})."
            )
        spiking_backbone = config.vision_backbone in SPIKING_BACKBONES
        if spiking_backbone:  # LeRobot builds torchvision's ResNet-18; its backbone is replaced below
            config.vision_backbone = "resnet18"
        try:
            super().__init__(config, **kwargs)
        finally:
            if spiking_backbone:
                config.vision_backbone = "spiking_resnet18"
        if spiking_backbone and config.image_features:
            encoders = self.diffusion.rgb_encoder
            for encoder in encoders if isinstance(encoders, nn.ModuleList) else [encoders]:
                encoder.backbone = SpikingResNet18(config)  # the same feature-map shape
        # DiffusionModel built the ANN U-Net; read its FiLM input size (step embedding +
        # observation features, as LeRobot computed them) and put the spiking U-Net in its place.
        ann_unet = getattr(self.diffusion.unet, "_orig_mod", self.diffusion.unet)
        cond_dim = ann_unet.down_modules[0][0].cond_encoder[-1].in_features
        unet = SpikingConditionalUnet1d(config, global_cond_dim=cond_dim - config.diffusion_step_embed_dim)
        self.diffusion.unet = unet
        if config.init_from is not None and not _LOADING_CHECKPOINT.get():
            warm_start(self, config.init_from)
        self.refiner_from_path = False
        if config.has_refiner:
            self.diffusion.refiner = self._make_refiner(unet.global_cond_dim)
        if config.compile_model:
            # Module.compile compiles in place: unlike torch.compile(unet), it adds no
            # `_orig_mod.` prefix to the state dict, so checkpoints load across compile settings.
            unet.compile(mode=config.compile_mode)

    def _make_refiner(self, global_cond_dim: int) -> nn.Module:
        """The refiner's U-Net: read from ``refiner_path`` for a new policy, or for a checkpoint
        whose config does not know the refiner's widths; otherwise built empty for the
        checkpoint's weights (then ``refiner_path`` is not read: it may be gone)."""
        config = self.config
        if _LOADING_CHECKPOINT.get() and config.refiner_down_dims is not None:
            return build_refiner(config, global_cond_dim)
        if config.refiner_path is None:
            raise ValueError(
                f"`refiner_down_dims`={config.refiner_down_dims} is set but `refiner_path` is not: a new "
                "policy takes its refiner's weights from `refiner_path` (a LeRobot diffusion checkpoint)."
            )
        refiner, config.refiner_down_dims = load_refiner(config)
        self.refiner_from_path = True
        return refiner

    @property
    def spiking_unet(self) -> SpikingConditionalUnet1d:
        return self.diffusion.unet

    @property
    def refiner(self) -> nn.Module | None:
        """The float U-Net of the last ``refiner_steps`` denoising steps, or None (SDP alone)."""
        return getattr(self.diffusion, "refiner", None)

    def refined_timesteps(self) -> set[int]:
        """The diffusion timesteps of the sampler's last ``refiner_steps`` denoising steps."""
        if self.refiner is None or self.config.refiner_steps == 0:
            return set()
        steps, k = self.diffusion.num_inference_steps, self.config.refiner_steps
        if k >= steps:
            raise ValueError(
                f"`refiner_steps`={k} leaves no denoising step to SDP with num_inference_steps={steps}; "
                "lower refiner_steps (0: SDP alone)."
            )
        scheduler = self.diffusion.noise_scheduler
        scheduler.set_timesteps(steps)  # as the sampling loop will
        return {int(t) for t in scheduler.timesteps[len(scheduler.timesteps) - k :]}

    def get_optim_params(self) -> list[dict]:
        """Two parameter groups: the network's weights (a frozen refiner's left out), and the LCMT
        threshold parameters m of every LIF layer (the U-Net's, and a spiking encoder's).

        m gets ``threshold_lr`` (None: the weights' ``optimizer_lr``) and no weight decay,
        which would pull every theta towards 0 whatever the loss says.
        """
        lifs = [m for m in self.diffusion.modules() if isinstance(m, LIFNode)]  # U-Net and encoder
        thresholds = [lif.m for lif in lifs if lif.threshold_mode == "lcmt"]
        ids = {id(p) for p in thresholds}
        weights = [p for p in self.diffusion.parameters() if id(p) not in ids and p.requires_grad]
        groups = [{"params": weights}]
        if thresholds:
            lr = self.config.optimizer_lr if self.config.threshold_lr is None else self.config.threshold_lr
            groups.append({"params": thresholds, "lr": lr, "weight_decay": 0.0})
        return groups

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Training/validation loss, plus spiking diagnostics for ``lerobot-train``'s log.

        On CPU this turns on flush-to-zero for denormal floats (``torch.set_flush_denormal``,
        process-wide): backpropagation through the deep spiking layers of a trained SDP makes
        gradients below 1.2e-38, and x86 arithmetic on denormals is slow enough to make a
        training step several times slower. Flushed values are < 1.2e-38.
        """
        if self.diffusion.unet.decoder.conv.weight.device.type == "cpu":
            torch.set_flush_denormal(True)
        self._check_observation(batch, history=True, training=True)
        distill = self.training and self.config.teacher_path is not None
        if distill:
            captured = {}
            handle = self.diffusion.unet.register_forward_hook(
                lambda module, args, out: captured.update(args=args, out=out)
            )
            try:
                loss, _ = super().forward(batch)
            finally:
                handle.remove()
        else:
            loss, _ = super().forward(batch)
        diagnostics = self.spiking_diagnostics()
        if distill:
            teacher_loss = self._teacher_loss(batch, **captured)
            loss = loss + self.config.teacher_weight * teacher_loss
            diagnostics["teacher_loss"] = teacher_loss.item()
        if self.config.spike_rate_weight > 0 and self.training:
            rate = torch.stack([lif.firing_rate for _, lif in self.spiking_unet.lif_nodes()]).mean()
            penalty = self.config.spike_rate_weight * torch.relu(rate - self.config.spike_rate_target)
            loss = loss + penalty
            diagnostics["spike_penalty"] = penalty.item()
        return loss, diagnostics

    def _teacher_loss(self, batch: dict[str, Tensor], args: tuple, out: Tensor) -> Tensor:
        """MSE between the student's denoiser output ``out`` and the teacher's at the same noisy
        chunk and timestep (``args``) and the same observation, over every horizon step."""
        device = out.device
        teacher = self.__dict__.get("_teacher")  # not a submodule: not saved, moved or optimized
        if teacher is None:
            teacher = self.__dict__["_teacher"] = load_teacher(self.config, device)
        elif next(teacher.parameters()).device != device:
            teacher.to(device)
        with torch.no_grad():
            cond = teacher.diffusion._prepare_global_conditioning(self._stack_images(batch))
            target = teacher.diffusion.unet(*args, global_cond=cond)
        return torch.nn.functional.mse_loss(out, target)

    @torch.no_grad()
    def spiking_diagnostics(self) -> dict[str, float]:
        """Mean firing rate of the last training forward, and how the LIF thresholds spread.

        ``threshold_min/mean/max`` run over every channel of every layer; ``threshold_std`` is
        the mean over layers of the across-channel std of theta (0 while LCMT has not made
        channels differ), ``threshold_std_max`` the largest of them.
        """
        lifs = [lif for _, lif in self.spiking_unet.lif_nodes()]
        per_layer = [lif.threshold for lif in lifs]
        thresholds = torch.cat(per_layer)
        layer_std = torch.stack([t.std(unbiased=False) for t in per_layer])
        stats = [thresholds.min(), thresholds.mean(), thresholds.max(), layer_std.mean(), layer_std.max()]
        rates = [lif.firing_rate.detach() for lif in lifs if lif.firing_rate is not None]
        if rates:
            stats.append(torch.stack(rates).mean())
        values = torch.stack(stats).tolist()  # one device sync for all of them
        names = ["threshold_min", "threshold_mean", "threshold_max", "threshold_std", "threshold_std_max"]
        out = dict(zip(names, values[:5], strict=True))
        if rates:
            out["firing_rate"] = values[5]
        return out

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        # from select_action the history is in the queues; called directly, it is in the batch
        self._check_observation(batch, history=not any(self._queues.values()))
        refined = self.refined_timesteps()
        unet = self.diffusion.unet
        if refined:
            self.diffusion.unet = RefinedDenoiser(unet, self.refiner, refined)
        try:
            actions = super().predict_action_chunk(batch, noise=noise)
        finally:
            self.diffusion.unet = unet
        if not torch.isfinite(actions).all():
            raise FloatingPointError(
                "SDP generated a non-finite action chunk (NaN or inf); refusing to return it. "
                "Check the checkpoint weights and the normalization statistics."
            )
        return actions

    @torch.no_grad()
    def predict_action_chunk_online(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """The chunk for one new observation per env, its history taken from the queues.

        ``batch`` holds one observation per env, (batch, *shape), as ``select_action`` takes it; it
        joins the history queues (the first fills them, as in ``select_action``) and the chunk of
        ``n_action_steps`` actions from the current step is returned, shape (batch,
        n_action_steps, action dim). The action queue is left alone: a caller that runs the chunk
        itself, such as LeRobot's async policy server, needs no ``select_action``. ``reset()``
        starts a new history.
        """
        self._check_observation(batch, history=False)
        self._check_batch_size(batch)
        batch = self._stack_images({k: v for k, v in batch.items() if k != ACTION})
        self._queues = populate_queues(self._queues, batch)
        return self.predict_action_chunk(batch, noise=noise)

    def _stack_images(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """A copy of ``batch`` with the cameras stacked under ``observation.images``, as
        DiffusionPolicy's forward and select_action hand them to the diffusion model."""
        batch = dict(batch)
        if self.config.image_features:
            batch[OBS_IMAGES] = torch.stack([batch[k] for k in self.config.image_features], dim=-4)
        return batch

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        # Checked on every call, not only when a new chunk is generated, so a bad sensor
        # reading fails at once instead of being queued for a later step.
        self._check_observation(batch, history=False)
        self._check_batch_size(batch)
        return super().select_action(batch, noise=noise)

    def _check_observation(self, batch: dict[str, Tensor], history: bool, training: bool = False) -> None:
        """Every input feature present as a tensor of the weights' dtype, shaped (batch,
        n_obs_steps, *shape) with ``history`` or (batch, *shape) without, at least one sample in
        the batch, free of NaN and inf: a clear error naming the key, not a shape error deep in
        the U-Net or a NaN action. Values are not judged by their size: the policy takes raw or
        normalized tensors, as LeRobot's ``diffusion`` does (the preprocessor normalizes, and
        warns of observations far outside the training data, :mod:`lerobot_sdp.processor_sdp`)."""
        dtype = self.diffusion.unet.decoder.conv.weight.dtype
        if training and "action_is_pad" not in batch:
            raise KeyError(
                "`action_is_pad` is missing from the training batch: the loss masks the actions past an "
                "episode's end with it. LeRobotDataset adds it with the policy's `action_delta_indices` "
                "(lerobot-train does); a hand-made batch needs a boolean (batch, horizon) tensor, all "
                "False where every action is real."
            )
        keys = [*self.config.input_features, *([ACTION] if training else [])]
        for key in keys:
            if key not in batch:
                inputs = sorted(self.config.input_features)
                raise KeyError(f"`{key}` is missing from the batch; the policy's inputs are {inputs}.")
            value = batch[key]
            if not isinstance(value, Tensor):
                raise TypeError(
                    f"`{key}` is a {type(value).__name__}; the policy expects a torch.Tensor of dtype {dtype} "
                    "(for numpy: torch.from_numpy(x).float())."
                )
            if key == ACTION:
                expected, where = (self.config.horizon, *self.config.action_feature.shape), " (horizon first)"
            elif history:
                expected = (self.config.n_obs_steps, *self.config.input_features[key].shape)
                where = f" (n_obs_steps={self.config.n_obs_steps} observations on dim 1)"
            else:
                expected = tuple(self.config.input_features[key].shape)
                where = " (one observation per env: select_action keeps the history)"
            if tuple(value.shape[1:]) != expected or value.ndim != len(expected) + 1:
                raise ValueError(
                    f"`{key}` has shape {tuple(value.shape)}; the policy expects "
                    f"(batch, {', '.join(map(str, expected))}){where}."
                )
            if value.dtype != dtype:
                raise TypeError(f"`{key}` has dtype {value.dtype}; the policy expects {dtype}.")
            if value.shape[0] == 0:
                what = "to train on" if training else "to generate an action for"
                raise ValueError(f"`{key}` holds an empty batch (batch size 0): there is nothing {what}.")
            if not torch.isfinite(value).all():
                bad = (~torch.isfinite(value)).nonzero()[0].tolist()
                what = "to train on it" if training else "to generate an action"
                raise ValueError(f"`{key}` contains NaN or inf (first at index {bad}); refusing {what}.")

    def _check_batch_size(self, batch: dict[str, Tensor]) -> None:
        """The observation's batch is the one whose history and actions are queued."""
        size = batch[next(iter(self.config.input_features))].shape[0]
        for key, queue in self._queues.items():
            if queue and queue[-1].shape[0] != size:
                raise ValueError(
                    f"select_action got a batch of {size} observations, but the queued `{key}` holds a batch "
                    f"of {queue[-1].shape[0]}; call policy.reset() when the batch changes (a new episode or "
                    "another number of envs)."
                )

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, **kwargs):
        """LeRobot's loader, with errors that name the checkpoint: a path that is neither a folder
        nor a Hub repo id, a damaged ``config.json``, and a saved normalizer that lacks a feature's
        statistics or holds them in another shape (:func:`~lerobot_sdp.processor_sdp.check_saved_normalizer`:
        LeRobot loads the preprocessor from the same place). ``init_from`` is not read."""
        loading = _LOADING_CHECKPOINT.set(True)
        try:
            policy = super().from_pretrained(pretrained_name_or_path, **kwargs)
        except HFValidationError as e:
            raise FileNotFoundError(
                f"no SDP checkpoint at {pretrained_name_or_path}: it is not a local folder, nor a Hub repo id "
                f"({e})."
            ) from e
        except json.JSONDecodeError as e:
            raise ValueError(
                f"the config.json of {pretrained_name_or_path} is not valid JSON ({e}); the checkpoint is "
                "damaged: save or download it again."
            ) from e
        finally:
            _LOADING_CHECKPOINT.reset(loading)
        hub_kwargs = {
            k: kwargs[k] for k in ("revision", "cache_dir", "token", "local_files_only") if k in kwargs
        }
        check_saved_normalizer(policy.config, pretrained_name_or_path, **hub_kwargs)
        if Path(pretrained_name_or_path).is_dir():  # where generate_model_card looks for energy.json
            policy.checkpoint_folder = Path(pretrained_name_or_path)
        return policy

    def generate_model_card(
        self,
        dataset_repo_id: str,
        model_type: str,
        license: str | None,
        tags: list[str] | None,
        cfg=None,
        dataset_meta=None,
    ) -> ModelCard:
        """LeRobot's card plus what SDP needs (:mod:`lerobot_sdp.model_card`); ``push_model_to_hub``
        writes it as the repo's README.md."""
        return make_model_card(
            self.config,
            dataset_repo_id,
            license,
            tags,
            cfg=cfg,
            dataset_meta=dataset_meta,
            checkpoint_folder=getattr(self, "checkpoint_folder", None),
        )

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        try:
            missing, unexpected = load_model_as_safetensor(
                model, model_file, strict=False, device=resolve_safetensors_device(map_location)
            )
        except SafetensorError as e:  # truncated or not a safetensors file
            raise ValueError(f"cannot read the weights file {model_file}: {e}") from e
        except RuntimeError as e:  # shape mismatches
            raise ValueError(
                f"weights in {model_file} do not fit the configured SDP architecture: {e}"
            ) from e
        if getattr(model, "refiner_from_path", False):  # read from refiner_path, not in this file
            missing = [k for k in missing if not k.startswith("diffusion.refiner.")]
        if missing or unexpected:
            hint = ""
            if any(".cond_encoder." in key for key in unexpected):  # LeRobot's DiffusionConditionalUnet1d
                hint = (
                    "\n  The unexpected keys are the layers of LeRobot's Diffusion U-Net: this looks like a "
                    "`diffusion` checkpoint whose config.json says `sdp`; load it with LeRobot's DiffusionPolicy."
                )
            raise ValueError(
                f"weights in {model_file} do not fit the configured SDP architecture.\n"
                f"  missing keys ({len(missing)}): {sorted(missing)[:20]}\n"
                f"  unexpected keys ({len(unexpected)}): {sorted(unexpected)[:20]}{hint}"
            )
        return model
