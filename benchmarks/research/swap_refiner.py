"""Save a hybrid checkpoint: a trained SDP's spiking U-Net with another LeRobot ANN as its refiner.

    python -m benchmarks.research.swap_refiner outputs/twt_s1001/sdp/checkpoints/last/pretrained_model \\
        outputs/steps_frontier/ann16_s1001/checkpoints/last/pretrained_model outputs/hybrid16_s1001

The refiner is frozen and only samples, so SDP's training never reads it: the saved policy is the
one that ``lerobot-sdp-train-with-teacher --refiner_down_dims=<the ANN's widths>`` trains, up to the
training's randomness, without training SDP again. The SDP's own refiner, if any, is dropped; its
weights, processors and ``train_config.json`` are kept, so ``benchmarks.steps_frontier`` groups the
result by the SDP's training seed. The ANN must fit as ``refiner_path`` does.
"""

import argparse
import copy
import shutil
from pathlib import Path

from lerobot_sdp import SpikingDiffusionPolicy

WEIGHTS = "model.safetensors"


def swap_refiner(sdp: Path, refiner: Path, out: Path, refiner_steps: int = 2) -> SpikingDiffusionPolicy:
    """The SDP at ``sdp`` with the ANN at ``refiner`` for its last ``refiner_steps``, saved to ``out``."""
    if out.exists():
        raise FileExistsError(f"{out} exists: give a new folder for the hybrid checkpoint")
    trained = SpikingDiffusionPolicy.from_pretrained(sdp)  # with its own refiner, if any
    weights = {k: v for k, v in trained.state_dict().items() if not k.startswith("diffusion.refiner.")}
    config = copy.deepcopy(trained.config)
    config.refiner_path, config.refiner_down_dims, config.refiner_steps = str(refiner), None, refiner_steps
    config.init_from = None  # the trained weights replace any warm start; restored below for the record
    hybrid = SpikingDiffusionPolicy(config)
    missing, unexpected = hybrid.load_state_dict(weights, strict=False)
    missing = [k for k in missing if not k.startswith("diffusion.refiner.")]
    if missing or unexpected:
        raise ValueError(f"{sdp}: weights do not fit SDP: missing {missing[:5]}, unexpected {unexpected[:5]}")
    hybrid.config.init_from = trained.config.init_from
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(sdp, tmp, ignore=shutil.ignore_patterns("config.json", WEIGHTS))
    hybrid.save_pretrained(tmp)
    tmp.rename(out)  # whole or not at all
    return hybrid


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sdp", type=Path, help="a saved SDP policy folder")
    parser.add_argument("refiner", type=Path, help="a saved LeRobot diffusion policy folder")
    parser.add_argument("out", type=Path, help="the new checkpoint folder")
    parser.add_argument("--refiner-steps", type=int, default=2)
    args = parser.parse_args(argv)
    hybrid = swap_refiner(args.sdp, args.refiner, args.out, args.refiner_steps)
    print(
        f"{args.out}: SDP {hybrid.config.down_dims} + ANN {hybrid.config.refiner_down_dims} for the last "
        f"{hybrid.config.refiner_steps} steps"
    )


if __name__ == "__main__":
    main()
