"""LIF dynamics (Eq. 4-5), surrogate gradient (Eq. 7) and LCMT threshold gradient (Eq. 9-11)."""

import math

import pytest
import torch

from lerobot_sdp.spiking.lif import (
    RESETS,
    FusedLIFFunction,
    LIFNode,
    lif_multistep_reference,
    m_from_threshold,
    stagger_offsets,
    threshold_from_m,
)
from lerobot_sdp.spiking.surrogate import (
    SURROGATES,
    ATan,
    OneSidedRectangle,
    Rectangle,
    Sigmoid,
    SurrogateSpike,
    Triangle,
    make_surrogate,
)


def _seq(values):
    """(T,) values -> (T, N=1, C=1, L=1) currents."""
    return torch.tensor(values, dtype=torch.float64).view(-1, 1, 1, 1)


@pytest.mark.parametrize("fused", [True, False])
def test_lif_matches_hand_computed_sequence(fused):
    # tau = 0.25, theta = 0.5:
    # t0 u=0.3 -> 0; t1 u=0.25*0.3+0.3=0.375 -> 0; t2 u=0.25*0.375+0.6=0.69375 -> 1 (reset to 0);
    # t3 u=0+0.1=0.1 -> 0; t4 u=0.025+0.49=0.515 -> 1; t5 u=0+0.5=0.5 -> 1 (H(0) = 1).
    lif = LIFNode(1, tau=0.25, threshold_init=0.5, fused=fused).double()
    spikes = lif(_seq([0.3, 0.3, 0.6, 0.1, 0.49, 0.5]))
    assert spikes.flatten().tolist() == [0, 0, 1, 0, 1, 1]


def test_lif_without_reset_would_fire_differently():
    # After a spike the membrane is reset: a neuron that fired at t0 with u=0.9 must not carry
    # 0.25*0.9 into t1, so 0.4 alone stays below threshold.
    lif = LIFNode(1, tau=0.25, threshold_init=0.5).double()
    assert lif(_seq([0.9, 0.4])).flatten().tolist() == [1, 0]
    assert lif(_seq([0.1, 0.4])).flatten().tolist() == [0, 0]  # 0.025 + 0.4 < 0.5
    assert lif(_seq([0.4, 0.4])).flatten().tolist() == [0, 1]  # 0.1 + 0.4 >= 0.5


@pytest.mark.parametrize("tau", [0.25, 1.0])
def test_weakest_static_input_that_fires_is_theta_over_the_charge_sum(tau):
    # A static input x charges u[t] = x (1 + tau + ... + tau^t), so within T_S = 4 steps the
    # weakest x that fires at all is theta / sum_{k<4} tau^k: 0.5 / 1.328 = 0.376 for the
    # paper's tau 0.25 and 0.5 / 4 = 0.125 without leak (tau 1). Below that the channel is
    # silent: with tau 0.25 only x in [0.376, 0.5) is coded by a partial spike count.
    lif = LIFNode(1, tau=tau, threshold_init=0.5).double()
    xs = torch.linspace(0.001, 0.6, 600, dtype=torch.float64)
    counts = lif(xs.view(1, 1, 1, -1).expand(4, 1, 1, -1)).sum(0).flatten()
    weakest = xs[counts > 0].min().item()
    expected = 0.5 / sum(tau**k for k in range(4))
    assert expected <= weakest < expected + 0.001
    assert counts[xs >= 0.5].eq(4).all()  # at or above threshold: a spike every step


def _spike_grad(surrogate, values, upstream=1.0):
    x = torch.tensor(values, dtype=torch.float64, requires_grad=True)
    s = SurrogateSpike.apply(x, surrogate)
    s.backward(torch.full_like(x, upstream))
    return s.detach().tolist(), x.grad.tolist()


def test_surrogate_forward_is_heaviside_and_backward_is_eq7_window():
    s, grad = _spike_grad(OneSidedRectangle(0.5), [-0.1, 0.0, 0.25, 0.5, 0.51, 2.0], upstream=3.0)
    assert s == [0, 1, 1, 1, 1, 1]
    assert grad == [0, 3, 3, 3, 0, 0]


def test_eq7_window_is_configurable():
    assert _spike_grad(OneSidedRectangle(0.25), [0.2, 0.3])[1] == [1, 0]


def test_symmetric_rectangle_and_triangle_are_centred_on_the_threshold():
    x = [-0.3, -0.25, -0.1, 0.0, 0.1, 0.25, 0.3]
    assert _spike_grad(Rectangle(0.5), x)[1] == [0, 1, 1, 1, 1, 1, 0]
    assert _spike_grad(Triangle(0.5), x)[1] == pytest.approx([0.4, 0.5, 0.8, 1.0, 0.8, 0.5, 0.4])
    assert _spike_grad(Triangle(0.5), [-0.6, 0.5, 0.7])[1] == [0, 0, 0]


@pytest.mark.parametrize(
    "surrogate, primitive",
    [  # spikingjelly's smooth stand-ins for H, whose derivatives the surrogates must be
        (ATan(2.0), lambda x: torch.atan(math.pi / 2 * 2.0 * x) / math.pi + 0.5),
        (ATan(5.0), lambda x: torch.atan(math.pi / 2 * 5.0 * x) / math.pi + 0.5),
        (Sigmoid(4.0), lambda x: torch.sigmoid(4.0 * x)),
        (Sigmoid(1.5), lambda x: torch.sigmoid(1.5 * x)),
    ],
)
def test_smooth_surrogates_are_derivatives_of_spikingjelly_primitives(surrogate, primitive):
    x = torch.linspace(-3, 3, 121, dtype=torch.float64)
    xp = x.clone().requires_grad_()
    primitive(xp).sum().backward()
    s, grad = _spike_grad(surrogate, x.tolist())
    assert s == (x >= 0).double().tolist()  # forward stays the exact Heaviside
    assert torch.allclose(torch.tensor(grad, dtype=torch.float64), xp.grad)
    assert min(grad) > 0  # no input is cut off from the gradient


def test_make_surrogate_names_and_defaults():
    assert set(SURROGATES) == {"rect", "rect_symmetric", "triangle", "atan", "sigmoid"}
    assert make_surrogate("rect") == OneSidedRectangle(0.5)
    assert make_surrogate("triangle", window=0.3) == Triangle(0.3)
    assert make_surrogate("atan") == ATan(2.0) and make_surrogate("sigmoid") == Sigmoid(4.0)
    assert make_surrogate("atan", alpha=3.0) == ATan(3.0)
    with pytest.raises(ValueError, match="surrogate must be one of"):
        make_surrogate("erf")


def test_threshold_parametrisation_eq9_stays_in_open_interval():
    m = torch.linspace(-1e3, 1e3, 10001, dtype=torch.float64)
    theta = threshold_from_m(m)
    assert (theta > -1).all() and (theta < 1).all()
    for target in (-0.9, -0.2, 0.0, 0.5, 0.99):
        assert threshold_from_m(torch.tensor(m_from_threshold(target))).item() == pytest.approx(target)
    with pytest.raises(ValueError, match=r"\(-1, 1\)"):
        m_from_threshold(1.0)


def test_threshold_init_sets_every_channel():
    lif = LIFNode(7, threshold_init=0.3)
    assert torch.allclose(lif.threshold, torch.full((7,), 0.3))
    assert lif.m.shape == (7,)


@pytest.mark.parametrize("surrogate", [OneSidedRectangle(0.5), ATan(2.0)], ids=["eq7", "atan"])
def test_dl_dm_matches_eq11(surrogate):
    # tau = 0 removes the membrane memory and the reset path, so autograd's dL/dm must be
    # exactly Eq. 11: sum_t dL/ds * (-S'(u - theta)) * 1 / ((1 + m^2) sqrt(1 + m^2)),
    # summed over every position of the channel.
    torch.manual_seed(0)
    T, N, C, L = 4, 3, 5, 6
    for fused in (True, False):
        lif = LIFNode(C, tau=0.0, threshold_init=0.4, surrogate=surrogate, fused=fused).double()
        with torch.no_grad():
            lif.m.copy_(torch.randn(C, dtype=torch.float64))
        x = torch.rand(T, N, C, L, dtype=torch.float64) * 1.5 - 0.25
        w = torch.randn(T, N, C, L, dtype=torch.float64)  # dL/ds
        (lif(x) * w).sum().backward()
        m = lif.m.detach()
        theta = m / torch.sqrt(1 + m**2)
        z = x - theta.view(1, 1, C, 1)
        dS = surrogate.derivative(z)
        dtheta_dm = 1 / ((1 + m**2) * torch.sqrt(1 + m**2))
        expected = -(w * dS).sum(dim=(0, 1, 3)) * dtheta_dm
        assert torch.allclose(lif.m.grad, expected), fused
        assert lif.m.grad.abs().sum() > 0  # the test data exercises the window


@pytest.mark.parametrize("stagger", [0.0, 0.5], ids=["one threshold", "staggered"])
@pytest.mark.parametrize("soft_reset", [False, True], ids=["hard", "soft"])
@pytest.mark.parametrize("surrogate", [make_surrogate(name) for name in SURROGATES], ids=list(SURROGATES))
@pytest.mark.parametrize("tau", [0.25, 0.9, 1.0])
def test_fused_gradients_identical_to_reference(tau, surrogate, soft_reset, stagger):
    """The fused node subtracts the stagger offsets inside its loop; the reference, from its input."""
    torch.manual_seed(1)
    T, N, C, L = 4, 2, 6, 8
    x = torch.randn(T, N, C, L, dtype=torch.float64) * 0.6 + 0.3
    m = torch.randn(C, dtype=torch.float64)
    g = torch.randn(T, N, C, L, dtype=torch.float64)
    d = stagger_offsets(T, stagger).double()
    grads = []
    for fn in (
        lambda x, th: FusedLIFFunction.apply(
            x, th, tau, surrogate, soft_reset, d.tolist() if stagger else None
        ),
        lambda x, th: lif_multistep_reference(x - d.view(-1, 1, 1, 1), th, tau, surrogate, soft_reset),
    ):
        xi = x.clone().requires_grad_()
        mi = m.clone().requires_grad_()
        s = fn(xi, threshold_from_m(mi))
        (s * g).sum().backward()
        grads.append((s.detach(), xi.grad, mi.grad))
    (s_f, gx_f, gm_f), (s_r, gx_r, gm_r) = grads
    assert torch.equal(s_f, s_r)
    assert torch.allclose(gx_f, gx_r, atol=1e-12)
    assert torch.allclose(gm_f, gm_r, atol=1e-12)
    assert gx_f.abs().sum() > 0 and gm_f.abs().sum() > 0


def test_fused_gradcheck_against_reference_on_float32_default_path():
    torch.manual_seed(2)
    lif_f = LIFNode(4, fused=True)
    lif_r = LIFNode(4, fused=False)
    lif_r.load_state_dict(lif_f.state_dict())
    x = torch.randn(4, 3, 4, 5)
    outs = []
    for lif in (lif_f, lif_r):
        xi = x.clone().requires_grad_()
        lif(xi).pow(2).mul(torch.arange(5.0)).sum().backward()
        outs.append((xi.grad, lif.m.grad))
    assert torch.allclose(outs[0][0], outs[1][0])
    assert torch.allclose(outs[0][1], outs[1][1])


def test_fixed_threshold_mode_has_no_learnable_threshold():
    lif = LIFNode(3, threshold_mode="fixed", threshold_init=0.5, threshold_offset=-0.002)
    assert list(lif.parameters()) == []
    assert torch.allclose(lif.threshold, torch.full((3,), 0.498))
    x = torch.full((1, 1, 3, 1), 0.499)
    assert lif(x).flatten().tolist() == [1, 1, 1]


def test_channel_wise_thresholds_act_per_channel():
    lif = LIFNode(2, tau=0.0)
    with torch.no_grad():
        lif.m.copy_(torch.tensor([m_from_threshold(0.2), m_from_threshold(0.8)]))
    x = torch.full((1, 1, 2, 1), 0.5)
    assert lif(x).flatten().tolist() == [1, 0]


def test_without_stagger_a_static_current_fires_the_same_at_every_step():
    # the symptom threshold_stagger addresses: T_S copies of one bit
    lif = LIFNode(1, tau=0.0, threshold_init=0.5)
    xs = torch.linspace(-1, 2, 301)
    counts = lif(xs.view(1, 1, 1, -1).expand(4, 1, 1, -1)).sum(0).flatten()
    assert set(counts.tolist()) == {0.0, 4.0}


@pytest.mark.parametrize("fused", [True, False])
def test_staggered_thresholds_give_a_thermometer_code(fused):
    # tau 0 (no carry): step t fires iff x >= theta + d_t, d = [-0.5, -1/6, 1/6, 0.5] for stagger 1,
    # so the spike count over T_S = 4 grades a static x into 5 levels
    lif = LIFNode(1, tau=0.0, threshold_init=0.5, threshold_stagger=1.0, fused=fused)
    assert torch.allclose(stagger_offsets(4, 1.0), torch.tensor([-0.5, -1 / 6, 1 / 6, 0.5]))
    xs = torch.tensor([-0.1, 0.1, 0.4, 0.7, 1.1])  # thresholds 0, 1/3, 2/3, 1
    spikes = lif(xs.view(1, 1, 1, -1).expand(4, 1, 1, -1).contiguous()).squeeze(1).squeeze(1)
    assert spikes.sum(0).tolist() == [0, 1, 2, 3, 4]
    assert spikes[:, 2].tolist() == [1, 1, 0, 0]  # the low thresholds come first
    # with the paper's leak the offsets are in the current, so a step that did not fire
    # carries tau * (x - d_t) into the next
    lif = LIFNode(1, tau=0.25, threshold_init=0.5, threshold_stagger=1.0, fused=fused).double()
    d = stagger_offsets(4, 1.0).double()
    u0 = 0.2 - d[0]  # 0.7 >= 0.5: fires, reset
    u1 = 0.2 - d[1]  # 0.367 < 0.5
    u2 = 0.25 * u1 + 0.2 - d[2]  # 0.125 < 0.5
    assert u0 >= 0.5 > u1 and u2 < 0.5
    assert lif(_seq([0.2] * 4)).flatten().tolist() == [1, 0, 0, 0]
    assert stagger_offsets(1, 1.0).tolist() == [0.0]  # one step: nothing to stagger


def test_staggered_fused_gradients_identical_to_reference():
    torch.manual_seed(4)
    x = torch.randn(4, 2, 3, 5, dtype=torch.float64) * 0.6 + 0.3
    grads = []
    for fused in (True, False):
        lif = LIFNode(3, threshold_stagger=0.5, fused=fused).double()
        xi = x.clone().requires_grad_()
        lif(xi).mul(torch.arange(5.0, dtype=torch.float64)).sum().backward()
        grads.append((xi.grad, lif.m.grad))
    assert torch.allclose(grads[0][0], grads[1][0], atol=1e-12)
    assert torch.allclose(grads[0][1], grads[1][1], atol=1e-12)
    assert grads[0][1].abs().sum() > 0


def test_soft_reset_keeps_the_charge_above_threshold():
    # tau 1, theta 0.5, a constant 0.375 (exact in binary). Hard: 0.375, 0.75 (fire, 0), 0.375,
    # 0.75 (fire, 0), ...: the excess 0.25 is lost. Soft: 0.375, 0.75 (fire, 0.25), 0.625 (fire,
    # 0.125), 0.5 (fire, 0), 0.375, 0.75 (fire): the count follows 6 * 0.375 / 0.5 = 4.5.
    x = _seq([0.375] * 6).float()
    hard = LIFNode(1, tau=1.0, threshold_mode="fixed", threshold_init=0.5)
    soft = LIFNode(1, tau=1.0, threshold_mode="fixed", threshold_init=0.5, reset="soft")
    assert hard(x).flatten().tolist() == [0, 1, 0, 1, 0, 1]
    assert soft(x).flatten().tolist() == [0, 1, 1, 1, 0, 1]


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="threshold_mode"):
        LIFNode(2, threshold_mode="adaptive")
    with pytest.raises(ValueError, match="threshold_stagger"):
        LIFNode(2, threshold_stagger=-0.1)
    with pytest.raises(ValueError, match="reset"):
        LIFNode(2, reset="subtract")
    with pytest.raises(ValueError, match="channels"):
        LIFNode(2)(torch.zeros(4, 1, 3, 5))


def test_no_state_leaks_between_calls():
    lif = LIFNode(1, tau=1.0, threshold_init=0.5)
    x = _seq([0.3]).float()
    assert lif(x).item() == 0
    assert lif(x).item() == 0  # would be 1 if the previous call's 0.3 were still there
    assert not math.isnan(lif.threshold.item())


@pytest.mark.parametrize("reset", RESETS)
@pytest.mark.parametrize("stagger", [0.0, 0.5])
def test_inference_path_gives_the_same_spikes_as_training_paths(stagger, reset):
    torch.manual_seed(3)
    lif = LIFNode(5, tau=0.4, threshold_stagger=stagger, reset=reset)
    x = torch.randn(4, 2, 5, 7) * 0.8 + 0.3
    given = x.clone()
    with torch.no_grad():
        inference = lif(x)
    assert torch.equal(x, given)  # the inference loop resets in place, but never in the input
    training = lif(x)  # m requires grad: the fused autograd node
    lif.fused = False
    reference = lif(x)
    assert training.requires_grad and not inference.requires_grad
    assert torch.equal(inference, training) and torch.equal(inference, reference)
    assert 0 < inference.mean() < 1


@pytest.mark.parametrize("threshold_mode", ["lcmt", "fixed"])
def test_inference_follows_a_threshold_changed_in_place(threshold_mode):
    """The inference path caches theta and the offsets; a changed threshold must not be missed."""
    lif = LIFNode(2, tau=0.0, threshold_mode=threshold_mode, threshold_init=0.5, threshold_stagger=0.2)
    x = torch.full((4, 1, 2, 1), 0.35)  # offsets d_t = -0.1, -0.033, 0.033, 0.1

    def counts(x):
        with torch.no_grad():
            return lif(x).sum(0).flatten().tolist()

    assert counts(x) == [0, 0]  # 0.35 - d_t < 0.5
    ((name, value),) = lif.state_dict().items()
    new = m_from_threshold(0.3) if threshold_mode == "lcmt" else 0.3
    lif.load_state_dict({name: torch.full_like(value, new)})  # in place: same storage, new version
    assert counts(x) == [3, 3]  # 0.35 - d_t >= 0.3 for d_t <= 0.05
    lif.threshold_stagger = 0.0
    assert counts(x) == [4, 4]
    lif.threshold_stagger = 0.2
    assert counts(x) == [3, 3]
    assert counts(x[:2]) == [1, 1]  # T_S = 2: d_t = -0.1, 0.1
    if threshold_mode == "lcmt":  # an optimizer step moves m in place
        lif.m.grad = torch.full_like(lif.m, -1.0)
        torch.optim.SGD(lif.parameters(), lr=1.0).step()  # theta 0.3 -> 0.83
        assert counts(x) == [0, 0]


def test_threshold_and_membrane_stay_fp32_for_bf16_input():
    """AMP on CPU hands the LIF bf16 currents; a threshold of 0.499 must not round to bf16's 0.498."""
    dtype = torch.bfloat16
    lif = LIFNode(1, threshold_mode="fixed", threshold_init=0.5, threshold_offset=-0.001)
    below = torch.tensor(0.498046875, dtype=dtype)  # exact in bf16, and < 0.499
    assert below.float().item() == 0.498046875 and torch.tensor(0.499, dtype=dtype).item() == below.item()
    spikes = lif(below.view(1, 1, 1, 1))
    assert spikes.dtype == dtype and spikes.item() == 0
    assert lif(torch.tensor(0.5, dtype=dtype).view(1, 1, 1, 1)).item() == 1
    # the charge carried over is fp32 too: a bf16 membrane (u rounded to 8 bits at every
    # timestep) flips 579 of these 800k spikes
    lif = LIFNode(1, threshold_mode="fixed", threshold_init=0.5)
    x = (torch.randn(4, 1, 1, 200_000, generator=torch.Generator().manual_seed(0)) * 0.3 + 0.25).to(dtype)
    assert torch.equal(lif(x).float(), lif(x.float()))


def test_lcmt_under_cpu_autocast_trains_fp32_thresholds():
    torch.manual_seed(0)
    lif = LIFNode(3)
    conv = torch.nn.Conv1d(3, 3, 1)
    x = torch.randn(4, 2, 3, 5)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        current = conv(x.flatten(0, 1)).view(4, 2, 3, 5)
        assert current.dtype == torch.bfloat16
        spikes = lif(current)
    assert spikes.dtype == torch.bfloat16
    (spikes.float() * torch.arange(5.0)).sum().backward()
    assert lif.m.dtype == lif.m.grad.dtype == torch.float32 and lif.m.grad.abs().min() > 0
    assert conv.weight.grad is not None and conv.weight.grad.abs().sum() > 0
