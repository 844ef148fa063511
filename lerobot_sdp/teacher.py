"""A LeRobot ``diffusion`` checkpoint (an ANN) as SDP's teacher, its warm start and its refiner.

With ``teacher_path`` set, every training step also runs the teacher's U-Net on the student's
own noisy action chunk, diffusion timestep and observation, and adds
``teacher_weight x MSE(student output, teacher output)`` to the data loss (knowledge
distillation, Hinton et al. 2015, on the denoiser's output). The teacher's output is its estimate
of the clean chunk given the noisy one, where the data gives one sample of it.

The teacher is loaded through LeRobot (``DiffusionPolicy.from_pretrained``) at the first training
step, kept outside the module tree (so it is neither saved in the SDP checkpoint nor moved or
optimized with it) and never loaded to evaluate. Both policies read the same normalized batch,
so the teacher must have been trained on the same dataset with the same normalization.

With ``init_from`` set, a new SDP starts from that checkpoint's weights wherever a layer of the
spiking U-Net has a counterpart of the same shape in LeRobot's (:func:`warm_start`): the convs,
GroupNorms, FiLM maps and step MLP. The ANN's first conv, which reads the action, seeds the
temporal encoding block; its last 1x1 conv seeds the decoding block's. What has no counterpart
(the first residual block's first conv, the GroupNorms after the residual and the down- and
upsampling convs, the LIF thresholds, the decoder's timestep weights and condition skip) keeps
its own initialisation. With ``vision_backbone="spiking_resnet18"``, the ANN's float ResNet-18
(GroupNorm) seeds every conv and GroupNorm of the spiking one, which has the same layout.

With ``refiner_path`` set, that checkpoint's U-Net, of any width, becomes a frozen part of the
policy (:func:`load_refiner`, :func:`build_refiner`) that denoises the last ``refiner_steps``
steps of every chunk (:class:`~lerobot_sdp.modeling_sdp.SpikingDiffusionPolicy`). Besides the
teacher's checks, it must share the U-Net fields that shape its condition (:data:`REFINER_FIELDS`).
"""

import copy
import logging
import re

import torch
from huggingface_hub.errors import HFValidationError
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalUnet1d, DiffusionPolicy

from lerobot_sdp.spiking_resnet import SPIKING_BACKBONES

# Fields whose values must agree for the teacher's output to be a target for the student's.
MATCHING_FIELDS = (
    "n_obs_steps",
    "horizon",
    "prediction_type",
    "num_train_timesteps",
    "beta_schedule",
    "beta_start",
    "beta_end",
)


WHY_IT_MUST_FIT = {
    "teacher_path": "so its output is no target for SDP's",
    "init_from": "so its weights were trained for another task",
    "refiner_path": "so its U-Net cannot finish SDP's chunks",
}

# U-Net fields a refiner must share with SDP besides MATCHING_FIELDS: they shape the condition
# (diffusion-step embedding and FiLM) that the refiner reads from SDP's sampling loop.
REFINER_FIELDS = ("kernel_size", "n_groups", "diffusion_step_embed_dim", "use_film_scale_modulation")


def teacher_mismatches(student, teacher) -> list[str]:
    """Every way the teacher's config does not fit the SDP ``student``'s, as ``"field: teacher X, SDP Y"``."""
    out = []
    for name in MATCHING_FIELDS:
        if getattr(teacher, name) != getattr(student, name):
            out.append(f"{name}: teacher {getattr(teacher, name)!r}, SDP {getattr(student, name)!r}")
    for kind in ("input_features", "output_features"):
        mine, theirs = getattr(student, kind), getattr(teacher, kind)
        shapes = {k: tuple(f.shape) for k, f in mine.items()}
        teacher_shapes = {k: tuple(f.shape) for k, f in theirs.items()}
        if shapes != teacher_shapes:
            out.append(f"{kind}: teacher {teacher_shapes}, SDP {shapes}")
    used = {f.type.value for f in [*student.input_features.values(), *student.output_features.values()]}
    for key in sorted(used):
        mine, theirs = student.normalization_mapping.get(key), teacher.normalization_mapping.get(key)
        if mine != theirs:
            out.append(
                f"normalization_mapping[{key!r}]: teacher {getattr(theirs, 'value', theirs)!r}, "
                f"SDP {getattr(mine, 'value', mine)!r}"
            )
    return out


def load_teacher(config, device: torch.device) -> DiffusionPolicy:
    """The frozen teacher at ``config.teacher_path``, checked against ``config``, in eval mode on ``device``."""
    return load_ann(config.teacher_path, config, device, field="teacher_path")


def load_ann(path: str, config, device: torch.device, field: str) -> DiffusionPolicy:
    """The LeRobot ``diffusion`` policy at ``path`` (the value of the config ``field``), checked
    against the SDP ``config``, frozen, in eval mode on ``device``."""
    try:
        teacher_config = PreTrainedConfig.from_pretrained(path)
    except (HFValidationError, FileNotFoundError, OSError) as e:
        raise FileNotFoundError(
            f"`{field}` {path!r}: no LeRobot checkpoint there (a folder with config.json and "
            f"model.safetensors, or a Hub repo id) ({e})."
        ) from e
    if teacher_config.type != "diffusion":
        raise ValueError(
            f"`{field}` {path!r} holds a {teacher_config.type!r} policy; it must be a LeRobot "
            "`diffusion` policy (an ANN)."
        )
    problems = teacher_mismatches(config, teacher_config)
    if problems:
        raise ValueError(
            f"`{field}` {path!r} does not fit this SDP, {WHY_IT_MUST_FIT[field]}:\n  "
            + "\n  ".join(problems)
            + "\nTrain the ANN with the same features, horizon, noise schedule, prediction type and "
            "normalization (configs/diffusion_pusht_keypoints.json matches the SDP defaults)."
        )
    teacher_config.device = str(device)
    try:
        teacher = DiffusionPolicy.from_pretrained(path, config=teacher_config, strict=True)
    except (FileNotFoundError, OSError) as e:
        raise FileNotFoundError(f"`{field}` {path!r}: cannot read its weights ({e}).") from e
    teacher.to(device).eval().requires_grad_(False)
    return teacher


# LeRobot's DiffusionConditionalUnet1d state-dict names -> SpikingConditionalUnet1d's, applied in
# turn. The ANN's first residual block reads the action; SDP's reads C0 spike channels, so that
# block's first conv seeds the encoding block instead, and its residual 1x1 conv has no counterpart.
ANN_TO_SDP_KEYS = (
    (r"^unet\.down_modules\.0\.0\.conv1\.block\.0\.", "unet.encoder.conv."),
    (r"^unet\.down_modules\.0\.0\.conv1\.block\.1\.", "unet.encoder.norm."),
    (r"\.conv([12])\.block\.0\.", r".conv\1."),
    (r"\.conv([12])\.block\.1\.", r".norm\1."),
    (r"\.cond_encoder\.1\.", ".film.1."),
    (r"\.residual_conv\.(weight|bias)$", r".residual_conv.0.\1"),
    (r"^unet\.(down|up)_modules\.(\d+)\.2\.", r"unet.\1_modules.\2.2.conv."),  # down/upsampling conv
    (r"^unet\.final_conv\.0\.block\.0\.", "unet.final_conv.conv."),
    (r"^unet\.final_conv\.0\.block\.1\.", "unet.final_conv.norm."),
    (r"^unet\.final_conv\.1\.", "unet.decoder.conv."),
)


# LeRobot's ResNet-18 backbone is torchvision's children in a Sequential (0 conv1, 1 bn1 as a
# GroupNorm, 4-7 layer1-4 of two BasicBlocks each); SpikingResNet18 names them conv1, norm1 and
# blocks 0-7, with the same shapes.
_RESNET_BLOCK = re.compile(
    r"^(rgb_encoder(?:\.\d+)?\.backbone)\.([4-7])\.([01])\.(conv[12]|bn[12]|downsample)\."
)
_RESNET_STEM = re.compile(r"^(rgb_encoder(?:\.\d+)?\.backbone)\.([01])\.")
_SPIKING_BLOCK_PART = {"bn1": "norm1", "bn2": "norm2", "downsample": "shortcut"}  # convs keep their names


def sdp_key(ann_key: str, spiking_backbone: bool = False) -> str:
    """The name in SDP's ``diffusion`` state dict that the ANN's tensor ``ann_key`` maps to; with
    ``spiking_backbone``, LeRobot's ResNet-18 tensors map onto
    :class:`~lerobot_sdp.spiking_resnet.SpikingResNet18`'s."""
    for pattern, replacement in ANN_TO_SDP_KEYS:
        ann_key = re.sub(pattern, replacement, ann_key)
    if spiking_backbone:
        ann_key = _RESNET_STEM.sub(lambda m: f"{m[1]}.{('conv1', 'norm1')[int(m[2])]}.", ann_key)
        ann_key = _RESNET_BLOCK.sub(
            lambda m: (
                f"{m[1]}.blocks.{2 * (int(m[2]) - 4) + int(m[3])}.{_SPIKING_BLOCK_PART.get(m[4], m[4])}."
            ),
            ann_key,
        )
    return ann_key


def warm_start(policy, path: str) -> list[str]:
    """Copy the weights of the LeRobot ``diffusion`` checkpoint at ``path`` (``init_from``) into
    ``policy``'s diffusion model wherever they have a counterpart (:func:`sdp_key`; an image
    encoder is LeRobot's in both, or its ResNet-18 seeds SDP's spiking one); the names copied, in
    SDP's naming.

    A counterpart of another shape means another architecture (``down_dims``, ``kernel_size``,
    observation features): refused, naming the tensors, rather than started half-copied.
    """
    ann = load_ann(path, policy.config, torch.device("cpu"), field="init_from")
    target = policy.diffusion.state_dict()
    spiking_backbone = policy.config.vision_backbone in SPIKING_BACKBONES
    copies, misfits, orphans = {}, [], []
    for ann_key, value in ann.diffusion.state_dict().items():
        key = sdp_key(ann_key, spiking_backbone)
        if key not in target:
            if spiking_backbone and ".backbone." in key:
                orphans.append(ann_key)
            continue
        if target[key].shape != value.shape:
            misfits.append(f"{ann_key} {tuple(value.shape)} -> {key} {tuple(target[key].shape)}")
        else:
            copies[key] = value
    if misfits or not copies:
        raise ValueError(
            f"`init_from` {path!r}: its U-Net is not this SDP's (compare down_dims, kernel_size and the "
            f"observation features; the ANN has {list(ann.config.down_dims)}, SDP {list(policy.config.down_dims)}); "
            f"{len(misfits)} tensors differ in shape:\n  " + "\n  ".join(misfits[:20])
        )
    if orphans:  # a BatchNorm's running statistics: a GroupNorm's affine weights would not mean the same
        raise ValueError(
            f"`init_from` {path!r}: {len(orphans)} tensors of its ResNet-18 have no counterpart in the "
            f"spiking ResNet-18, whose norms are GroupNorms (train the ANN with use_group_norm=true, as "
            f"configs/diffusion_pusht_image.json does): {', '.join(orphans[:4])}, ..."
        )
    with torch.no_grad():
        for key, value in copies.items():
            target[key].copy_(value)
    kept = sorted(k for k in set(target) - set(copies) if not k.endswith(".m"))
    logging.info(
        f"init_from {path}: {len(copies)} tensors copied; SDP's own init kept for the LIF thresholds and {kept}"
    )
    return sorted(copies)


def load_refiner(config) -> tuple[DiffusionConditionalUnet1d, tuple[int, ...]]:
    """The frozen U-Net of the ``diffusion`` checkpoint at ``config.refiner_path`` and its
    ``down_dims``, checked against the SDP ``config`` (as a teacher is, and on
    :data:`REFINER_FIELDS` and ``refiner_down_dims`` when that is set)."""
    ann = load_ann(config.refiner_path, config, torch.device("cpu"), field="refiner_path")
    problems = [
        f"{name}: refiner {getattr(ann.config, name)!r}, SDP {getattr(config, name)!r}"
        for name in REFINER_FIELDS
        if getattr(ann.config, name) != getattr(config, name)
    ]
    dims = tuple(ann.config.down_dims)
    if config.refiner_down_dims is not None and dims != tuple(config.refiner_down_dims):
        problems.append(
            f"down_dims: refiner {dims}, SDP's refiner_down_dims {tuple(config.refiner_down_dims)}"
        )
    if problems:
        raise ValueError(
            f"`refiner_path` {config.refiner_path!r} does not fit this SDP, {WHY_IT_MUST_FIT['refiner_path']}:\n  "
            + "\n  ".join(problems)
        )
    return ann.diffusion.unet, dims


def build_refiner(config, global_cond_dim: int) -> DiffusionConditionalUnet1d:
    """LeRobot's U-Net at ``config.refiner_down_dims`` and SDP's other U-Net fields, frozen; its
    weights come from a checkpoint."""
    refiner_config = copy.copy(config)
    refiner_config.down_dims = tuple(config.refiner_down_dims)
    return DiffusionConditionalUnet1d(refiner_config, global_cond_dim=global_cond_dim).requires_grad_(False)
