"""An ANN teacher for SDP: a frozen LeRobot ``diffusion`` policy whose denoiser SDP imitates.

With ``teacher_path`` set, every training step also runs the teacher's U-Net on the student's
own noisy action chunk, diffusion timestep and observation, and adds
``teacher_weight x MSE(student output, teacher output)`` to the data loss (knowledge
distillation, Hinton et al. 2015, on the denoiser's output). The teacher's output is its estimate
of the clean chunk given the noisy one, where the data gives one sample of it.

The teacher is loaded through LeRobot (``DiffusionPolicy.from_pretrained``) at the first training
step, kept outside the module tree (so it is neither saved in the SDP checkpoint nor moved or
optimized with it) and never loaded to evaluate. Both policies read the same normalized batch,
so the teacher must have been trained on the same dataset with the same normalization.
"""

import torch
from huggingface_hub.errors import HFValidationError
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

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
    path = config.teacher_path
    try:
        teacher_config = PreTrainedConfig.from_pretrained(path)
    except (HFValidationError, FileNotFoundError, OSError) as e:
        raise FileNotFoundError(
            f"`teacher_path` {path!r}: no LeRobot checkpoint there (a folder with config.json and "
            f"model.safetensors, or a Hub repo id) ({e})."
        ) from e
    if teacher_config.type != "diffusion":
        raise ValueError(
            f"`teacher_path` {path!r} holds a {teacher_config.type!r} policy; the teacher must be a "
            "LeRobot `diffusion` policy (an ANN)."
        )
    problems = teacher_mismatches(config, teacher_config)
    if problems:
        raise ValueError(
            f"`teacher_path` {path!r} does not fit this SDP, so its output is no target for SDP's:\n  "
            + "\n  ".join(problems)
            + "\nTrain the teacher with the same features, horizon, noise schedule, prediction type and "
            "normalization (configs/diffusion_pusht_keypoints.json matches the SDP defaults)."
        )
    teacher_config.device = str(device)
    teacher = DiffusionPolicy.from_pretrained(path, config=teacher_config, strict=True)
    teacher.to(device).eval().requires_grad_(False)
    return teacher
