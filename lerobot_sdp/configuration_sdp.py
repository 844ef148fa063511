"""Configuration of the Spiking Diffusion Policy (SDP), registered with LeRobot as ``"sdp"``."""

import logging
import math
from dataclasses import dataclass, field

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE

from lerobot_sdp.spiking import RESETS, SURROGATES
from lerobot_sdp.spiking_resnet import SPIKING_BACKBONES

THRESHOLD_MODES = ("lcmt", "fixed")
READOUTS = ("spikes", "membrane")


@PreTrainedConfig.register_subclass("sdp")
@dataclass
class SpikingDiffusionConfig(DiffusionConfig):
    """Configuration for :class:`~lerobot_sdp.modeling_sdp.SpikingDiffusionPolicy`.

    Every field of LeRobot's :class:`DiffusionConfig` keeps its meaning (observation
    encoders, noise scheduler, optimizer, ...); only the U-Net denoiser is spiking. The
    defaults are the paper's Push-T low-dimensional recipe (Chi et al.'s UNet low-dim
    setting): ``n_obs_steps=2, horizon=16, n_action_steps=8, down_dims=(256, 512, 1024),
    kernel_size=5, n_groups=8, diffusion_step_embed_dim=256``, 100 diffusion steps in training,
    ``squaredcos_cap_v2`` and clipped samples. Three defaults differ from ``DiffusionConfig``
    so that nothing needs the network or leaves inputs unscaled, and the sampler is the measured
    one:

    * ``normalization_mapping`` also maps ``"ENV"`` to MIN_MAX, so
      ``observation.environment_state`` (Push-T keypoints in pixels) reaches the network in
      [-1, 1], as in Chi et al. An ANN baseline should pass the same mapping.
    * ``pretrained_backbone_weights=None``: no ImageNet download for image inputs.
    * ``noise_scheduler_type="DDIM"`` with ``num_inference_steps=10``: at inference, 10 DDIM
      steps over the 100 trained ones, which covered more of Push-T than DDPM's 100 steps for SDP
      and the ANN alike, at a tenth of the energy and time per chunk (docs/results.md). Training
      is the same under either scheduler: both add noise with the same schedule over the
      ``num_train_timesteps`` steps. A checkpoint saved with DDPM keeps its sampler.

    ``vision_backbone`` takes torchvision's ResNets, as LeRobot's, or ``"spiking_resnet18"``:
    ResNet-18's layout in this package's LIF/LCMT neurons, its every conv but the stem reading
    spikes (:mod:`lerobot_sdp.spiking_resnet`; trained from scratch; not in the paper).

    Six defaults differ from the paper; without them SDP learns far less on the real Push-T
    data (``docs/research/``):

    * the spike's surrogate gradient is spikingjelly's ``"atan"`` (Eq. 7's one-sided rectangle
      gives no gradient to a neuron below its threshold);
    * the denoiser predicts the clean action (``prediction_type="sample"``; epsilon asks the
      binary network to carry the noisy input through to a precision a spike code lacks);
    * the learning rate is 1e-3 (LeRobot's Diffusion preset, 1e-4, is tuned for the ANN);
    * ``threshold_stagger=0.5`` and ``norm_over_time=True``: a thermometer code over the T_S
      steps instead of one bit repeated T_S times;
    * ``condition_skip=True``: a linear map of the condition added to the decoded chunk, a float
      path from the observed state to the near-term actions.

    The paper as written is ``configs/sdp_pusht_keypoints_paper.json``.

    SDP fields:
        snn_timesteps: T_S, SNN timesteps per denoiser call (paper: 4; Table III ablates 1-8).
        low_noise_snn_timesteps: T_S of the denoiser calls at diffusion timesteps
            t < ``low_noise_below``, in training and at inference, where the noise is low and
            the spike code's coarseness limits the chunk; the decoding block learns a weighted
            sum over these steps of its own. A chunk's energy counts each step at its own T_S.
            None: ``snn_timesteps`` at every t. Not in the paper.
        low_noise_below: the diffusion timestep (of ``num_train_timesteps``) below which
            ``low_noise_snn_timesteps`` applies; with DDIM-10 over 100 steps, 40 takes the last 4
            of the 10 steps (t = 30, 20, 10, 0).
        lif_tau: membrane decay factor tau of Eq. 4, in [0, 1].
        lif_reset: ``"hard"`` (Eq. 4: a neuron that fired restarts from 0) or ``"soft"`` (its
            threshold is subtracted, so the charge above it carries into the next SNN step;
            not in the paper).
        threshold_mode: ``"lcmt"`` (learnable channel-wise thresholds, Eq. 9-11) or
            ``"fixed"`` (one constant threshold for every channel; the rest of SDP unchanged, so
            not the SDDPM network of Table II).
        threshold_init: initial LCMT threshold theta_c, in (-1, 1) since theta = m / sqrt(1 + m^2);
            for ``"fixed"`` the constant threshold (> 0).
        threshold_offset: added to the fixed threshold (Table II sweeps -0.003 ... +0.003);
            must be 0 with ``"lcmt"``.
        surrogate: the surrogate derivative of the spike (``lerobot_sdp.spiking.SURROGATES``):
            ``"rect"`` is the paper's Eq. 7 (dS/dx = 1 for 0 <= u - theta <= w), one-sided, so a
            neuron below its threshold gets no gradient; ``"rect_symmetric"`` (|x| <= w/2),
            ``"triangle"`` (1 - |x|/w), ``"atan"`` and ``"sigmoid"`` (spikingjelly's forms).
        surrogate_window: width w of ``"rect"``, ``"rect_symmetric"`` and ``"triangle"``
            (the paper's w is 0.5).
        surrogate_alpha: sharpness of ``"atan"`` / ``"sigmoid"``; None takes spikingjelly's
            default (2 and 4, both a peak derivative of 1).
        threshold_lr: learning rate of the LCMT parameters m, which get their own optimizer
            group without weight decay (``get_optim_params``); None uses ``optimizer_lr``.
        threshold_stagger: spread s of fixed per-timestep threshold offsets, evenly spaced over
            [-s/2, s/2] across the T_S steps (``lerobot_sdp.spiking.stagger_offsets``). Every
            layer gets the same current at every SNN step, so with one threshold (s = 0, the
            paper) a channel carries one bit T_S times over; staggered, a thermometer code.
        norm_over_time: every GroupNorm of the U-Net takes its statistics over all T_S steps
            together (tdBN's idea, Zheng et al. 2021) instead of per step, so the extra spikes
            of a lower-threshold step are not normalized away. Not in the paper.
        condition_skip: add a linear map of the float condition (diffusion-step embedding and
            observation features, the FiLM input), one value per horizon step and action
            dimension and started at zero, to the decoding block's output. Near-term actions
            are close to a linear function of the observed state, which the spike code carries
            to the output only coarsely. Float MACs per denoiser call: condition size x horizon x
            action size. Not in the paper.
        readout: what the decoding block reads. ``"spikes"``: the last layer's spikes (the
            paper's Fig. 4(b)). ``"membrane"``: the membrane potential of a last layer that
            integrates its current without firing (``ConvNormIntegrator``), so the output is not
            quantized by that layer's spikes; the decoding conv's T_S x C0 x A x horizon MACs
            per denoiser call are then float MACs. Not in the paper.
        spike_rate_weight: weight w of a spike budget added to the training loss,
            w * max(0, r - spike_rate_target), where r is the mean over LIF layers of their
            firing rate in the training forward (differentiable through the surrogate). Fewer
            spikes are fewer accumulates (Eq. 14), so this trades accuracy for energy; 0 (the
            default) adds nothing. Logged as ``spike_penalty``. Not in the paper.
        spike_rate_target: the rate in [0, 1] below which the budget costs nothing.
        teacher_path: a LeRobot ``diffusion`` checkpoint (folder or Hub repo id) trained on the same
            data with the same features, horizon, noise schedule, prediction type and
            normalization. Each training step adds ``teacher_weight`` x the MSE between SDP's
            denoiser output and the frozen teacher's at the same noisy chunk, timestep and
            observation (:mod:`lerobot_sdp.teacher`). Loaded at the first training step only,
            never saved in the SDP checkpoint; logged as ``teacher_loss``. None: no teacher.
            Not in the paper.
        teacher_weight: weight of the teacher's term (> 0).
        init_from: a LeRobot ``diffusion`` checkpoint that fits as ``teacher_path`` does (it may be
            the same one) whose weights start a new SDP wherever a layer has a counterpart of the
            same shape (:func:`lerobot_sdp.teacher.warm_start`); an image ANN's ResNet-18 seeds the
            spiking ResNet-18 too. Read only when the policy is built from its config, never by
            ``from_pretrained``: resuming and evaluating do not need it.
            None: SDP's own initialisation. Not in the paper.
        refiner_path: a LeRobot ``diffusion`` checkpoint that fits as ``teacher_path`` does, with
            the same ``kernel_size``, ``n_groups``, ``diffusion_step_embed_dim`` and FiLM mode, of
            any ``down_dims``: its float U-Net denoises the last ``refiner_steps`` denoising steps
            at inference, where the noise is low and a spike code is coarse; SDP's spiking U-Net
            does the others. A hybrid, not a spiking network: ``lerobot-sdp-energy`` charges the
            refiner's MACs. Its weights are copied into the policy (frozen, never trained) and
            saved in its checkpoint, so the path is read only when a policy is built from its
            config or loaded from a checkpoint that holds no refiner. State inputs only (the
            refiner's condition is SDP's). None: no refiner. Not in the paper.
        refiner_steps: how many of the last denoising steps the refiner takes, fewer than
            ``num_inference_steps``; 0 samples with SDP alone and keeps the refiner in the policy.
        refiner_down_dims: the refiner's ``down_dims``, read from ``refiner_path`` when None; saved
            so that a checkpoint rebuilds its refiner without the path.
    """

    # Chi et al.'s Push-T low-dim recipe.
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    # None: horizon - n_action_steps - n_obs_steps + 1, the last start frame with a full action chunk
    drop_n_last_frames: int | None = None
    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 256
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    pretrained_backbone_weights: str | None = None
    noise_scheduler_type: str = "DDIM"
    num_inference_steps: int | None = 10
    prediction_type: str = "sample"
    optimizer_lr: float = 1e-3

    # Spiking U-Net.
    snn_timesteps: int = 4
    low_noise_snn_timesteps: int | None = None
    low_noise_below: int = 40
    lif_tau: float = 0.25
    lif_reset: str = "hard"
    threshold_mode: str = "lcmt"
    threshold_init: float = 0.5
    threshold_offset: float = 0.0
    surrogate: str = "atan"
    surrogate_window: float = 0.5
    surrogate_alpha: float | None = None
    threshold_lr: float | None = None
    threshold_stagger: float = 0.5
    norm_over_time: bool = True
    condition_skip: bool = True
    readout: str = "spikes"
    spike_rate_weight: float = 0.0
    spike_rate_target: float = 0.0
    teacher_path: str | None = None
    teacher_weight: float = 1.0
    init_from: str | None = None
    refiner_path: str | None = None
    refiner_steps: int = 2
    refiner_down_dims: tuple[int, ...] | None = None

    def __post_init__(self):
        try:
            self._validate()
        except ValueError as e:
            # draccus (lerobot-train / lerobot-eval's parser) replaces this message with its own
            # "could not decode" one; the log keeps the field's name in front of the user
            logging.getLogger(__name__).error("invalid SDP config: %s", e)
            raise

    def _validate(self) -> None:
        self._check_diffusion_fields()
        spiking_backbone = self.vision_backbone in SPIKING_BACKBONES
        if spiking_backbone:  # DiffusionConfig knows torchvision's ResNets only
            if self.pretrained_backbone_weights is not None:
                raise ValueError(
                    f"`vision_backbone`={self.vision_backbone!r} has no pretrained weights; set "
                    f"`pretrained_backbone_weights` to None (got {self.pretrained_backbone_weights!r})."
                )
            self.vision_backbone = "resnet18"
        try:
            super().__post_init__()
        finally:
            if spiking_backbone:
                self.vision_backbone = "spiking_resnet18"
        if self.drop_n_last_frames is None:
            self.drop_n_last_frames = self.horizon - self.n_action_steps - self.n_obs_steps + 1
        if not isinstance(self.snn_timesteps, int) or self.snn_timesteps < 1:
            raise ValueError(f"`snn_timesteps` must be an integer >= 1, got {self.snn_timesteps!r}.")
        low_t = self.low_noise_snn_timesteps
        if low_t is not None and (isinstance(low_t, bool) or not isinstance(low_t, int) or low_t < 1):
            raise ValueError(f"`low_noise_snn_timesteps` must be an integer >= 1 or None, got {low_t!r}.")
        if not 1 <= self.low_noise_below <= self.num_train_timesteps:
            raise ValueError(
                f"`low_noise_below` must lie in [1, num_train_timesteps={self.num_train_timesteps}], "
                f"got {self.low_noise_below}."
            )
        if not 0.0 <= self.lif_tau <= 1.0:
            raise ValueError(f"`lif_tau` must lie in [0, 1], got {self.lif_tau}.")
        if self.lif_reset not in RESETS:
            raise ValueError(f"`lif_reset` must be one of {RESETS}, got {self.lif_reset!r}.")
        if self.threshold_mode not in THRESHOLD_MODES:
            raise ValueError(
                f"`threshold_mode` must be one of {THRESHOLD_MODES}, got {self.threshold_mode!r}."
            )
        if self.threshold_mode == "lcmt":
            if not -1.0 < self.threshold_init < 1.0:
                raise ValueError(
                    f"`threshold_init` must lie in (-1, 1) with threshold_mode='lcmt' "
                    f"(theta = m / sqrt(1 + m^2)), got {self.threshold_init}."
                )
            if self.threshold_offset != 0.0:
                raise ValueError("`threshold_offset` applies to threshold_mode='fixed' only; set it to 0.")
        elif self.threshold_init + self.threshold_offset <= 0.0:
            raise ValueError(
                "`threshold_init` + `threshold_offset` must be > 0 with threshold_mode='fixed', "
                f"got {self.threshold_init} + {self.threshold_offset}."
            )
        if self.surrogate not in SURROGATES:
            raise ValueError(f"`surrogate` must be one of {sorted(SURROGATES)}, got {self.surrogate!r}.")
        if not self.surrogate_window > 0.0:
            raise ValueError(f"`surrogate_window` must be > 0, got {self.surrogate_window}.")
        if self.surrogate_alpha is not None and not self.surrogate_alpha > 0.0:
            raise ValueError(f"`surrogate_alpha` must be > 0 or None, got {self.surrogate_alpha}.")
        if self.readout not in READOUTS:
            raise ValueError(f"`readout` must be one of {READOUTS}, got {self.readout!r}.")
        if not self.threshold_stagger >= 0.0:
            raise ValueError(f"`threshold_stagger` must be >= 0, got {self.threshold_stagger}.")
        if not (math.isfinite(self.spike_rate_weight) and self.spike_rate_weight >= 0.0):
            raise ValueError(
                f"`spike_rate_weight` must be a finite number >= 0, got {self.spike_rate_weight}."
            )
        if not 0.0 <= self.spike_rate_target <= 1.0:
            raise ValueError(
                f"`spike_rate_target` must lie in [0, 1] (a firing rate), got {self.spike_rate_target}."
            )
        if not (math.isfinite(self.teacher_weight) and self.teacher_weight > 0.0):
            raise ValueError(f"`teacher_weight` must be a finite number > 0, got {self.teacher_weight}.")
        if self.threshold_lr is not None and not self.threshold_lr >= 0.0:
            raise ValueError(f"`threshold_lr` must be >= 0 or None, got {self.threshold_lr}.")
        self._check_refiner_fields()
        for dim in self.down_dims:
            if dim % self.n_groups != 0:
                raise ValueError(
                    f"every entry of `down_dims` must be divisible by `n_groups`={self.n_groups} "
                    f"(GroupNorm), got down_dims={tuple(self.down_dims)}."
                )
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                f"`n_action_steps` must be <= horizon - n_obs_steps + 1 = {self.horizon - self.n_obs_steps + 1}, "
                f"got {self.n_action_steps}."
            )

    @property
    def has_refiner(self) -> bool:
        return self.refiner_path is not None or self.refiner_down_dims is not None

    def _check_refiner_fields(self) -> None:
        steps = self.refiner_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise ValueError(f"`refiner_steps` must be an integer >= 0, got {steps!r}.")
        sampler_steps = self.num_inference_steps or self.num_train_timesteps
        if self.has_refiner and steps >= sampler_steps:
            raise ValueError(
                f"`refiner_steps`={steps} leaves no denoising step to SDP: it must be fewer than "
                f"num_inference_steps={sampler_steps}."
            )
        dims = self.refiner_down_dims
        if dims is not None:
            dims = self.refiner_down_dims = tuple(dims)
            if not dims or any(isinstance(d, bool) or not isinstance(d, int) or d < 1 for d in dims):
                raise ValueError(f"`refiner_down_dims` must be None or integers >= 1, got {dims}.")
            if any(d % self.n_groups for d in dims):
                raise ValueError(
                    f"every entry of `refiner_down_dims` must be divisible by `n_groups`={self.n_groups} "
                    f"(GroupNorm), got {dims}."
                )

    def _check_diffusion_fields(self) -> None:
        """The ``DiffusionConfig`` fields SDP uses, checked here: LeRobot checks few of them, and a
        bad one would otherwise fail deep inside the U-Net, the scheduler or the action queue."""
        for name in (
            "n_obs_steps",
            "horizon",
            "n_action_steps",
            "n_groups",
            "diffusion_step_embed_dim",
            "num_train_timesteps",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"`{name}` must be an integer >= 1, got {value!r}.")
        if (
            isinstance(self.kernel_size, bool)
            or not isinstance(self.kernel_size, int)
            or self.kernel_size % 2 == 0
        ):
            raise ValueError(
                "`kernel_size` must be an odd integer >= 1 (the U-Net's convs pad kernel_size // 2 on "
                f"each side to keep the horizon), got {self.kernel_size!r}."
            )
        dims = tuple(self.down_dims)
        if not dims or any(isinstance(d, bool) or not isinstance(d, int) or d < 1 for d in dims):
            raise ValueError(f"`down_dims` must be a non-empty sequence of integers >= 1, got {dims}.")
        if self.diffusion_step_embed_dim % 2:
            raise ValueError(
                "`diffusion_step_embed_dim` must be even (its sinusoidal embedding is sin and cos "
                f"halves), got {self.diffusion_step_embed_dim}."
            )
        steps = self.num_inference_steps
        if steps is not None and not (isinstance(steps, int) and 1 <= steps <= self.num_train_timesteps):
            raise ValueError(
                f"`num_inference_steps` must be None or an integer in [1, num_train_timesteps="
                f"{self.num_train_timesteps}], got {steps!r}."
            )
        if not self.optimizer_lr > 0:
            raise ValueError(f"`optimizer_lr` must be > 0, got {self.optimizer_lr}.")
        if self.drop_n_last_frames is not None and self.drop_n_last_frames < 0:
            raise ValueError(f"`drop_n_last_frames` must be None or >= 0, got {self.drop_n_last_frames}.")

    def validate_features(self) -> None:
        if self.robot_state_feature is None:
            present = sorted(self.input_features or {})
            raise ValueError(f"SDP needs the input feature `{OBS_STATE}`; the inputs are {present}.")
        if not self.image_features and self.env_state_feature is None:
            present = sorted(self.input_features or {})
            raise ValueError(
                f"SDP needs at least one image feature (`observation.image*`) or `{OBS_ENV_STATE}`; "
                f"the inputs are {present}."
            )
        if self.has_refiner and self.image_features:
            raise ValueError(
                "`refiner_path` takes state inputs only: with cameras, SDP's condition comes from its own "
                f"image encoder, which the refiner was not trained on (image features: {sorted(self.image_features)})."
            )
        super().validate_features()
