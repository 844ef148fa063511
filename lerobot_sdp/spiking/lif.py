"""Multi-step LIF neuron with learnable channel-wise membrane thresholds (LCMT).

The neuron follows the paper's Sec. III-C, one small named step each:

    charge  u[t] = tau * v[t-1] + x[t]                        (Eq. 4)
    fire    s[t] = H(u[t] - theta_c)                           (Eq. 5)
    reset   v[t] = u[t] * (1 - s[t])      (hard reset to 0, the (1 - s[t-1]) factor of Eq. 4)
       or   v[t] = u[t] - s[t] * theta_c  (soft reset: the charge above threshold is kept)

with v[-1] = 0, so membrane state never outlives one forward call. With ``threshold_stagger``
the current is x[t] - d_t, fixed offsets that stagger the threshold over the T_S steps
(:func:`stagger_offsets`; not in the paper).

Gradients (Eq. 6-11):

* the Heaviside step H is replaced in backward by a surrogate derivative dS/dx, x = u - theta
  (:mod:`lerobot_sdp.spiking.surrogate`; Eq. 7 is one of them);
* theta_c = m_c / sqrt(1 + m_c^2) (Eq. 9), so theta stays in (-1, 1);
* dL/dm_c = sum_t dL/ds * dS/dtheta * dtheta/dm (Eq. 11) with
  dtheta/dm = 1 / ((1 + m^2) sqrt(1 + m^2)) (Eq. 10). Since x = u - theta,
  ds/dtheta = -dS/dx: autograd keeps the minus sign that Eq. 11 leaves out.

Three implementations of the same maths live here:

* :func:`lif_multistep_reference`: the plain per-step form, one autograd node per
  charge/fire/reset, with :class:`SurrogateSpike` for H. It is the
  specification and is what the tests compare against.
* :class:`FusedLIFFunction`: one autograd node for the whole T_S loop. Forward runs the
  loop without building a graph; backward runs backpropagation through time by hand.
  Same gradients (checked by the tests), a fraction of the Python and autograd work.
* :func:`lif_inference_loop`: the forward alone, for calls without autograd, with the
  threshold and the stagger offsets built once per threshold value (:meth:`LIFNode.forward`).
"""

import math

import torch
from torch import Tensor, nn

from lerobot_sdp.spiking.surrogate import Surrogate, make_surrogate


def threshold_from_m(m: Tensor) -> Tensor:
    """Eq. 9: theta = m / sqrt(1 + m^2), which maps R onto (-1, 1)."""
    return m * torch.rsqrt(1 + m * m)


def m_from_threshold(theta: float) -> float:
    """Inverse of Eq. 9, for initialising m so that theta starts at a chosen value."""
    if not -1.0 < theta < 1.0:
        raise ValueError(f"an LCMT threshold must lie in (-1, 1), got {theta}")
    return theta / math.sqrt(1.0 - theta * theta)


def _channel_view(theta: Tensor, ndim: int) -> Tensor:
    """Shape a (C,) threshold to broadcast over (T, N, C, L, ...)."""
    return theta.view(1, 1, -1, *([1] * (ndim - 3)))


RESETS = ("hard", "soft")


def lif_multistep_reference(
    x_seq: Tensor, theta: Tensor, tau: float, surrogate: Surrogate, soft_reset: bool = False
) -> Tensor:
    """Plain multi-step LIF: x_seq (T, N, C, ...) float currents -> (T, N, C, ...) spikes."""
    theta = _channel_view(theta, x_seq.ndim)[0]
    v = torch.zeros_like(x_seq[0])
    spikes = []
    for x in x_seq:
        u = tau * v + x  # charge
        s = surrogate.spike(u - theta)  # fire
        v = u - s * theta if soft_reset else u * (1 - s)  # reset
        spikes.append(s)
    return torch.stack(spikes)


def lif_forward_loop(
    x_seq: Tensor,
    theta: Tensor,
    tau: float,
    u_seq: Tensor,
    soft_reset: bool,
    offsets: list[float] | None = None,
) -> Tensor:
    """The T_S loop of charge, fire, reset with three or four in-place kernels per timestep, no graph.

    ``theta`` broadcasts over one timestep (N, C, L); ``offsets`` are the stagger offsets d_t
    subtracted from the current at each step (:func:`stagger_offsets`), here, where u[t] is
    written, rather than as a pass of their own over the input. The membrane potentials are
    written into ``u_seq`` for the backward pass.
    """
    s_seq = torch.empty_like(x_seq)
    v = None
    for t in range(x_seq.shape[0]):
        d = offsets[t] if offsets else 0.0
        if v is None:  # charge
            u = torch.sub(x_seq[t], d, out=u_seq[t]) if d else u_seq[t].copy_(x_seq[t])
        else:
            u = torch.add(x_seq[t], v, alpha=tau, out=u_seq[t])
            if d:
                u.sub_(d)
        s = torch.ge(u, theta, out=s_seq[t])  # fire
        if t + 1 < x_seq.shape[0]:  # reset: u - s * theta, or u * (1 - s)
            v = torch.addcmul(u, s, theta, value=-1.0) if soft_reset else torch.addcmul(u, u, s, value=-1.0)
    return s_seq


def lif_inference_loop(
    x_seq: Tensor, theta: Tensor, tau: float, soft_reset: bool, overwrite_input: bool = False
) -> Tensor:
    """The T_S loop for inference: no stored potentials, and spikes kept as booleans.

    The hard reset u * (1 - s) zeroes the fired entries in place (out of place at t = 0, where u
    is the input, unless ``overwrite_input``), and the spikes become floats in one conversion at
    the end rather than one per timestep: at batch 1 each kernel launch costs more than its
    arithmetic, so fewer of them is what makes this loop faster.
    """
    fired = torch.empty(x_seq.shape, dtype=torch.bool, device=x_seq.device)
    v = None
    for t, (x, s) in enumerate(zip(x_seq.unbind(0), fired.unbind(0), strict=True)):
        u = x if v is None else torch.add(x, v, alpha=tau)  # charge
        torch.ge(u, theta, out=s)  # fire
        if t + 1 == x_seq.shape[0]:
            break
        if soft_reset:  # reset
            v = u - s * theta
        elif v is None and not overwrite_input:
            v = x.masked_fill(s, 0.0)
        else:
            v = u.masked_fill_(s, 0.0)
    return fired.to(x_seq.dtype)


class FusedLIFFunction(torch.autograd.Function):
    """The multi-step LIF as a single autograd node, with hand-written BPTT.

    Backward, with u[t+1] = tau v[t] + x[t+1] and the hard reset v[t] = u[t] (1 - s[t]):

        dL/dv[t] = tau * dL/du[t+1]
        dL/ds[t] = grad_out[t] - u[t] * dL/dv[t]          (through the reset, like autograd)
        dL/du[t] = dL/ds[t] * S'[t] + (1 - s[t]) * dL/dv[t]
        dL/dx[t] = dL/du[t];  dL/dtheta_c = -sum_{t, n, l} dL/ds[t] * S'[t]

    With the soft reset v[t] = u[t] - s[t] theta_c, dL/ds[t] = grad_out[t] - theta_c dL/dv[t],
    dL/du[t] = dL/ds[t] S'[t] + dL/dv[t], and dL/dtheta_c gains -sum s[t] dL/dv[t].

    ``offsets`` (T_S floats, or None) are the stagger offsets d_t, subtracted from the current
    x[t] inside the loop; being constants, they leave every formula above as it is.
    """

    @staticmethod
    def forward(
        ctx,
        x_seq: Tensor,
        theta: Tensor,
        tau: float,
        surrogate: Surrogate,
        soft_reset: bool = False,
        offsets: list[float] | None = None,
    ) -> Tensor:
        u_seq = torch.empty_like(x_seq)
        theta_view = _channel_view(theta, x_seq.ndim)[0]
        s_seq = lif_forward_loop(x_seq, theta_view, tau, u_seq, soft_reset, offsets)
        ctx.save_for_backward(u_seq, s_seq, theta)
        ctx.tau, ctx.surrogate, ctx.soft_reset = tau, surrogate, soft_reset
        return s_seq

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        u_seq, s_seq, theta = ctx.saved_tensors
        tau, soft, steps = ctx.tau, ctx.soft_reset, u_seq.shape[0]
        theta = _channel_view(theta, u_seq.ndim)[0]
        reduce_dims = [d for d in range(u_seq.ndim - 1) if d != 1]  # all but C of one step (N, C, L)
        grad_x = torch.empty_like(u_seq)  # the only allocation of the whole sequence's size
        grad_theta = u_seq.new_zeros(u_seq.shape[2]) if ctx.needs_input_grad[1] else None
        # one timestep at a time: each step's temporaries are a T_S-th of the sequence, which the
        # allocator reuses, where whole-sequence temporaries were mapped and faulted in afresh
        # at every layer of every training step (docs/speed.md)
        for t in range(steps - 1, -1, -1):
            surrogate = ctx.surrogate.derivative(u_seq[t] - theta)
            if t == steps - 1:
                grad_x[t].copy_(grad_out[t])
            else:  # grad_x[t + 1] is dL/du[t+1]; dL/dv[t] = tau * dL/du[t+1]
                reset_factor = theta if soft else u_seq[t]  # -dv[t]/ds[t]
                torch.addcmul(grad_out[t], reset_factor, grad_x[t + 1], value=-tau, out=grad_x[t])
            grad_x[t].mul_(surrogate)  # dL/ds[t] * S'[t]
            if grad_theta is not None:
                grad_theta -= grad_x[t].sum(dim=reduce_dims)
                if soft and t < steps - 1:  # dv[t]/dtheta = -s[t]
                    grad_theta -= tau * (s_seq[t] * grad_x[t + 1]).sum(dim=reduce_dims)
            if t < steps - 1:  # + dv[t]/du[t] * tau * dL/du[t+1]: 1 (soft) or 1 - s[t] (hard)
                grad_x[t].add_(grad_x[t + 1], alpha=tau)
                if not soft:
                    grad_x[t].addcmul_(s_seq[t], grad_x[t + 1], value=-tau)
        return grad_x, grad_theta, None, None, None, None


def stagger_offsets(timesteps: int, stagger: float, device=None) -> Tensor:
    """Per-timestep offsets d_t, evenly spaced over [-stagger / 2, stagger / 2] (zeros for T_S = 1).

    Subtracted from the input current at step t, d_t raises the threshold that a fresh membrane
    (t = 0, or just reset) meets to theta_c + d_t. Every SDP layer sees the same current at all
    T_S steps (the encoding block repeats its static input, the FiLM condition is shared), so
    with one threshold a channel either fires at every step or at none: T_S copies of one bit.
    Staggered thresholds turn the T_S steps into a thermometer code of that current instead.
    """
    if timesteps == 1:
        return torch.zeros(1, device=device)
    return stagger * (torch.arange(timesteps, device=device, dtype=torch.float32) / (timesteps - 1) - 0.5)


class LIFNode(nn.Module):
    """Multi-step LIF neuron over (T_S, N, C, L) input currents, giving binary spikes.

    Args:
        channels: number of channels C; LCMT learns one threshold per channel.
        tau: membrane decay factor of Eq. 4 (the paper's tau; 0.25 by default).
        threshold_mode: ``"lcmt"`` learns theta_c = m_c / sqrt(1 + m_c^2) per channel
            (Eq. 9-11); ``"fixed"`` uses the constant ``threshold_init + threshold_offset``
            for every channel (the threshold ablation of Table II, inside SDP; not the SDDPM network).
        threshold_init: initial (lcmt) or constant (fixed) threshold.
        threshold_offset: added to the fixed threshold (Table II's +/-0.001 ... 0.003).
        surrogate: the surrogate derivative of H (a :class:`Surrogate`, or a name in
            :data:`SURROGATES` with its default width).
        fused: use :class:`FusedLIFFunction` (default) rather than the plain reference loop.
        reset: ``"hard"`` sets a neuron that fired to 0 (the paper's Eq. 4); ``"soft"``
            subtracts its threshold, keeping the charge above it (not in the paper).
        threshold_stagger: spread of the per-timestep offsets of :func:`stagger_offsets`
            (0: the paper's neuron, one threshold at every step).
    """

    def __init__(
        self,
        channels: int,
        tau: float = 0.25,
        threshold_mode: str = "lcmt",
        threshold_init: float = 0.5,
        threshold_offset: float = 0.0,
        surrogate: Surrogate | str = "atan",
        fused: bool = True,
        threshold_stagger: float = 0.0,
        reset: str = "hard",
    ):
        super().__init__()
        if threshold_mode not in ("lcmt", "fixed"):
            raise ValueError(f"threshold_mode must be 'lcmt' or 'fixed', got {threshold_mode!r}")
        if reset not in RESETS:
            raise ValueError(f"reset must be one of {RESETS}, got {reset!r}")
        self.reset = reset
        self.channels = channels
        self.tau = float(tau)
        self.threshold_mode = threshold_mode
        self.surrogate = make_surrogate(surrogate) if isinstance(surrogate, str) else surrogate
        self.fused = fused
        if threshold_stagger < 0:
            raise ValueError(f"threshold_stagger must be >= 0, got {threshold_stagger}")
        self.threshold_stagger = float(threshold_stagger)
        self._constants = None  # (key, theta, stagger offsets) for calls without autograd
        self.firing_rate: Tensor | None = None  # mean spike rate of the last training forward, with its graph
        if threshold_mode == "lcmt":
            self.m = nn.Parameter(torch.full((channels,), m_from_threshold(threshold_init)))
        else:
            self.register_buffer(
                "fixed_threshold", torch.full((channels,), float(threshold_init + threshold_offset))
            )

    @property
    def threshold(self) -> Tensor:
        """Per-channel threshold theta_c, shape (C,)."""
        if self.threshold_mode == "lcmt":
            return threshold_from_m(self.m)
        return self.fixed_threshold

    def forward(self, x_seq: Tensor) -> Tensor:
        if x_seq.shape[2] != self.channels:
            raise ValueError(
                f"LIFNode expects {self.channels} channels on dim 2, got shape {tuple(x_seq.shape)}"
            )
        # Membrane potential and threshold in fp32 whatever the input dtype (AMP gives bf16 or
        # fp16 currents): bf16 has 8 significant bits, so a threshold of 0.499 would become
        # 0.498 and tau * v would lose the charge it carries over. Spikes are exact in any
        # dtype, so they go back out in the input's.
        out_dtype = x_seq.dtype
        x_seq = x_seq.float()
        needs_graph = torch.is_grad_enabled() and (
            x_seq.requires_grad or (self.threshold_mode == "lcmt" and self.m.requires_grad)
        )
        if self.fused and not needs_graph:
            theta, offsets = self._inference_constants(x_seq)
            if offsets is not None:  # a new tensor, which the loop may then overwrite
                x_seq = x_seq - offsets
            spikes = lif_inference_loop(x_seq, theta, self.tau, self.reset == "soft", offsets is not None)
        elif self.fused:
            offsets = None
            if self.threshold_stagger:
                offsets = stagger_offsets(x_seq.shape[0], self.threshold_stagger).tolist()
            spikes = FusedLIFFunction.apply(
                x_seq, self.threshold.float(), self.tau, self.surrogate, self.reset == "soft", offsets
            )
        else:
            if self.threshold_stagger:
                offsets = stagger_offsets(x_seq.shape[0], self.threshold_stagger, x_seq.device)
                x_seq = x_seq - offsets.view(-1, *([1] * (x_seq.ndim - 1)))
            spikes = lif_multistep_reference(
                x_seq, self.threshold.float(), self.tau, self.surrogate, self.reset == "soft"
            )
        if self.training:  # for the training log and the spike budget; inference skips it
            self.firing_rate = spikes.mean()  # differentiable through the surrogate
        return spikes.to(out_dtype)

    def _inference_constants(self, x_seq: Tensor) -> tuple[Tensor, Tensor | None]:
        """theta shaped for one timestep of ``x_seq``, and the stagger offsets (or None), cached.

        Without autograd both stay the same from call to call until the threshold changes, and
        building them takes about ten small kernels per layer. The cache is keyed on the
        threshold tensor's storage and version (an optimizer step or ``load_state_dict`` bumps
        the version, ``.to()`` gives new storage), on ``threshold_stagger``, and on the input's
        T_S, rank and device.
        """
        source = self.m if self.threshold_mode == "lcmt" else self.fixed_threshold
        key = (
            source.data_ptr(),
            source._version,
            self.threshold_stagger,
            x_seq.shape[0],
            x_seq.ndim,
            x_seq.device,
        )
        if self._constants is None or self._constants[0] != key:
            with torch.no_grad():
                theta = _channel_view(self.threshold.float(), x_seq.ndim)[0]
                offsets = None
                if self.threshold_stagger:
                    offsets = stagger_offsets(x_seq.shape[0], self.threshold_stagger, x_seq.device)
                    offsets = offsets.view(-1, *([1] * (x_seq.ndim - 1)))
            self._constants = (key, theta, offsets)
        return self._constants[1], self._constants[2]

    def extra_repr(self) -> str:
        stagger = f", threshold_stagger={self.threshold_stagger}" if self.threshold_stagger else ""
        reset = ", reset='soft'" if self.reset == "soft" else ""
        return f"{self.channels}, tau={self.tau}, threshold_mode={self.threshold_mode!r}, surrogate={self.surrogate}{stagger}{reset}"
