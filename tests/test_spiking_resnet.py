"""The spiking ResNet-18 observation encoder (``vision_backbone="spiking_resnet18"``)."""

import pytest
import torch
import torchvision
from lerobot.configs.types import FeatureType, PolicyFeature
from torch import nn

from lerobot_sdp import SpikingDiffusionPolicy
from lerobot_sdp.energy import OperationCounter, measure_energy
from lerobot_sdp.spiking import LIFNode
from lerobot_sdp.spiking_resnet import SpikingResNet18

from .conftest import fits_sdp, save_ann, small_config

IMAGE = {
    "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
    "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 72, 72)),
}


def _policy(**overrides):
    torch.manual_seed(0)
    config = small_config(input_features=dict(IMAGE), crop_shape=(64, 64), num_inference_steps=2, **overrides)
    return SpikingDiffusionPolicy(config).eval()


def _encoder(policy):
    """The camera's encoder (LeRobot keeps one per camera in a ModuleList, or one shared)."""
    encoders = policy.diffusion.rgb_encoder
    return encoders[0] if isinstance(encoders, nn.ModuleList) else encoders


def _batch(seed=0, history=True):
    g = torch.Generator().manual_seed(seed)
    lead = (2, 2) if history else (2,)
    return {
        "observation.state": torch.rand(*lead, 2, generator=g) * 2 - 1,
        "observation.image": torch.rand(*lead, 3, 72, 72, generator=g),
    }


def test_its_feature_map_has_resnet18s_shape_and_holds_firing_rates():
    encoder = SpikingResNet18(small_config()).eval()  # T_S = 4
    images = torch.rand(2, 3, 84, 84)
    torch_resnet = nn.Sequential(*list(torchvision.models.resnet18().children())[:-2])
    rates = encoder(images)
    assert rates.shape == torch_resnet(images).shape == (2, 512, 3, 3)
    assert ((rates * 4).round() == rates * 4).all() and rates.min() >= 0 and rates.max() <= 1
    assert rates.sum() > 0  # it fires: the default thresholds let a random image through


def test_every_conv_but_the_stem_reads_spikes_and_the_residual_adds_floats():
    encoder = SpikingResNet18(small_config()).eval()
    inputs = {}

    def record(name):
        def hook(module, args, out):
            inputs.setdefault(name, args[0])

        return hook

    for name, m in encoder.named_modules():
        if isinstance(m, nn.Conv2d):
            m.register_forward_hook(record(name))
    sums = []
    block = encoder.blocks[1]  # an identity shortcut: conv2's current plus the input spikes
    block.lif2.register_forward_pre_hook(lambda m, args: sums.append(args[0]))
    encoder(torch.rand(1, 3, 64, 64))
    binary = {name for name, x in inputs.items() if ((x == 0) | (x == 1)).all()}
    assert set(inputs) - binary == {"conv1"}
    assert binary == encoder.spike_input_convs()
    assert len(binary) == 19  # 16 block convs and 3 shortcut convs
    assert sums and not ((sums[0] == 0) | (sums[0] == 1)).all()


def test_an_image_sdp_with_the_spiking_encoder_acts_trains_and_round_trips(tmp_path):
    policy = _policy(vision_backbone="spiking_resnet18")
    assert isinstance(_encoder(policy).backbone, SpikingResNet18)
    assert policy.config.vision_backbone == "spiking_resnet18"
    noise = torch.randn(2, 16, 2, generator=torch.Generator().manual_seed(0))
    before = policy.predict_action_chunk(_batch(), noise=noise)
    assert torch.isfinite(before).all()
    policy.save_pretrained(tmp_path / "sdp")
    loaded = SpikingDiffusionPolicy.from_pretrained(tmp_path / "sdp")
    assert isinstance(_encoder(loaded).backbone, SpikingResNet18)
    loaded.reset()
    assert torch.equal(loaded.predict_action_chunk(_batch(), noise=noise), before)
    # trained end to end: the encoder's weights and LCMT thresholds get gradients, the thresholds
    # in their own optimizer group
    policy.train()
    batch = {
        **_batch(),
        "action": torch.rand(2, 16, 2),
        "action_is_pad": torch.zeros(2, 16, dtype=torch.bool),
    }
    policy.forward(batch)[0].backward()
    backbone = _encoder(policy).backbone
    assert backbone.blocks[3].conv1.weight.grad.abs().sum() > 0
    encoder_m = {id(m.m) for m in backbone.modules() if isinstance(m, LIFNode)}
    assert backbone.lif1.m.grad.abs().sum() > 0  # the stem LIF's thresholds learn too
    groups = policy.get_optim_params()
    assert encoder_m <= {id(p) for p in groups[1]["params"]} and groups[1]["weight_decay"] == 0.0


def test_init_from_an_image_ann_starts_the_spiking_encoder_from_its_resnet18(tmp_path):
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    from lerobot_sdp.teacher import sdp_key

    image_ann = dict(input_features=dict(IMAGE), crop_shape=(64, 64), **fits_sdp())
    save_ann(tmp_path / "ann", use_group_norm=True, **image_ann)
    trained = DiffusionPolicy.from_pretrained(tmp_path / "ann")
    with torch.no_grad():  # as if trained: no two GroupNorms alike
        for p in trained.diffusion.rgb_encoder.parameters():
            p.add_(torch.randn_like(p))
    trained.save_pretrained(tmp_path / "ann")
    ann = trained.diffusion.state_dict()
    warm = _policy(vision_backbone="spiking_resnet18", init_from=str(tmp_path / "ann")).diffusion.state_dict()
    plain = _policy(vision_backbone="spiking_resnet18").diffusion.state_dict()
    resnet = {k: v for k, v in ann.items() if k.startswith("rgb_encoder.0.backbone.")}  # one camera
    assert len(resnet) == 3 + 8 * 6 + 3 * 3  # the stem, 8 blocks, 3 shortcuts: weights and GroupNorms
    # every tensor of the spiking ResNet-18 but its LIF thresholds comes from LeRobot's ResNet-18
    spiking = {k for k in warm if k.startswith("rgb_encoder.0.backbone.") and not k.endswith(".m")}
    assert {sdp_key(k, spiking_backbone=True) for k in resnet} == spiking
    for key, value in resnet.items():
        assert torch.equal(warm[sdp_key(key, spiking_backbone=True)], value), key
    for ann_key, key in [
        ("backbone.0.weight", "backbone.conv1.weight"),  # the stem
        ("backbone.1.bias", "backbone.norm1.bias"),
        ("backbone.5.0.downsample.0.weight", "backbone.blocks.2.shortcut.0.weight"),  # layer2's first block
        ("backbone.7.1.bn2.weight", "backbone.blocks.7.norm2.weight"),  # layer4's last
    ]:
        assert torch.equal(warm[f"rgb_encoder.0.{key}"], ann[f"rgb_encoder.0.{ann_key}"]), key
        assert not torch.equal(warm[f"rgb_encoder.0.{key}"], plain[f"rgb_encoder.0.{key}"]), key
    # the keypoint head is LeRobot's in both; the thresholds are SDP's own
    assert torch.equal(warm["rgb_encoder.0.out.weight"], ann["rgb_encoder.0.out.weight"])
    lif = "rgb_encoder.0.backbone.blocks.0.lif1.m"
    assert torch.equal(warm[lif], plain[lif])
    # a float-encoder SDP keeps LeRobot's names; a shared encoder maps as one per camera does
    assert sdp_key("rgb_encoder.backbone.4.0.bn1.weight") == "rgb_encoder.backbone.4.0.bn1.weight"
    assert sdp_key("rgb_encoder.backbone.4.0.bn1.weight", spiking_backbone=True) == (
        "rgb_encoder.backbone.blocks.0.norm1.weight"
    )
    # a BatchNorm ResNet's weights would mean something else under the encoder's GroupNorms
    save_ann(tmp_path / "batchnorm", use_group_norm=False, **image_ann)
    with pytest.raises(
        ValueError, match=r"`init_from`.*60 tensors.*use_group_norm=true.*backbone\.1\.running_mean"
    ):
        _policy(vision_backbone="spiking_resnet18", init_from=str(tmp_path / "batchnorm"))
    float_warm = _policy(
        init_from=str(tmp_path / "batchnorm")
    ).diffusion.state_dict()  # a float encoder takes it
    batchnorm = DiffusionPolicy.from_pretrained(tmp_path / "batchnorm").diffusion.state_dict()
    stat = "rgb_encoder.0.backbone.1.running_mean"
    assert torch.equal(float_warm[stat], batchnorm[stat])


def test_the_spiking_encoder_needs_no_pretrained_weights():
    with pytest.raises(ValueError, match="`vision_backbone`='spiking_resnet18' has no pretrained weights"):
        small_config(
            vision_backbone="spiking_resnet18", pretrained_backbone_weights="ResNet18_Weights.IMAGENET1K_V1"
        )


def test_energy_counts_the_encoders_spikes_against_the_same_convs_dense():
    spiking = _policy(vision_backbone="spiking_resnet18")
    float_encoder = _policy()
    torch.manual_seed(0)
    report = measure_energy(spiking, [_batch()], progress=False)
    float_report = measure_energy(float_encoder, [_batch()], progress=False)
    # the ANN's encoder is LeRobot's float ResNet-18: the same convs, so the same dense MACs
    assert report.encoder_macs_per_chunk == float_report.encoder_macs_per_chunk > 0
    assert float_report.encoder_sops_per_chunk == 0
    # SDP's float MACs: the stem, the spatial softmax's 1x1 conv and the output Linear
    encoder = _encoder(spiking)
    counter = OperationCounter(
        encoder, snn_timesteps=4, spike_layers=encoder.backbone.spike_input_convs("backbone.")
    )
    with torch.no_grad():
        encoder(torch.rand(4, 3, 72, 72))  # 2 samples x 2 observation frames
    counter.remove()
    floats = {r.name for r in counter.results() if r.kind == "float"}
    assert floats == {"backbone.conv1", "pool.nets", "out"}
    assert report.encoder_float_macs_per_chunk == pytest.approx(
        sum(r.macs for r in counter.results() if r.kind == "float") / 2
    )
    assert report.encoder_sops_per_chunk > 0
    whole = report.whole_policy()["fp32-45nm"]
    assert whole["SDP"]["observation encoder"] < whole["ANN"]["observation encoder"]
    assert whole["ANN"]["observation encoder"] == pytest.approx(
        float_report.whole_policy()["fp32-45nm"]["ANN"]["observation encoder"]
    )
