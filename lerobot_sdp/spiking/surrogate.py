"""Surrogate gradients of the spike: the Heaviside step H(x) forward, a chosen dS/dx backward.

x = u - theta is the membrane potential's distance to the threshold. The paper's Eq. 7 is the
one-sided rectangle (dS/dx = 1 for 0 <= x <= 0.5); the others are a symmetric rectangle, a
triangle, and spikingjelly's ``surrogate.ATan`` and ``surrogate.Sigmoid``. Every surrogate keeps
the forward pass exact; only the gradient differs.
"""

import math
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class Surrogate:
    """The surrogate derivative dS/dx that stands in for the Heaviside step's in backward.

    Every surrogate keeps the forward pass exact (s = H(x) = 1[x >= 0]); only the gradient
    differs. Subclasses implement :meth:`derivative`; they are frozen dataclasses, so a
    surrogate is a hashable constant that autograd nodes and ``torch.compile`` can hold.
    """

    def derivative(self, x: Tensor) -> Tensor:
        raise NotImplementedError

    def spike(self, x: Tensor) -> Tensor:
        """H(x) with this surrogate's gradient."""
        return SurrogateSpike.apply(x, self)


@dataclass(frozen=True)
class OneSidedRectangle(Surrogate):
    """The paper's Eq. 7: dS/dx = 1 for 0 <= x <= window (0.5), else 0.

    Only neurons that fired, by at most ``window``, get gradient: a neuron below threshold
    gets none, so a silent channel never learns to fire.
    """

    window: float = 0.5

    def derivative(self, x: Tensor) -> Tensor:
        return ((x >= 0) & (x <= self.window)).to(x.dtype)


@dataclass(frozen=True)
class Rectangle(Surrogate):
    """Eq. 7's window centred on the threshold: dS/dx = 1 for |x| <= window / 2."""

    window: float = 0.5

    def derivative(self, x: Tensor) -> Tensor:
        return (x.abs() <= self.window / 2).to(x.dtype)


@dataclass(frozen=True)
class Triangle(Surrogate):
    """dS/dx = max(0, 1 - |x| / window): peak 1 at the threshold, zero beyond +/- window."""

    window: float = 0.5

    def derivative(self, x: Tensor) -> Tensor:
        return (1 - x.abs() / self.window).clamp_min(0)


@dataclass(frozen=True)
class ATan(Surrogate):
    """spikingjelly's ``surrogate.ATan``: S = arctan(pi/2 alpha x) / pi + 1/2, so
    dS/dx = (alpha / 2) / (1 + (pi/2 alpha x)^2). Non-zero everywhere: no neuron is ever cut
    off from the gradient, however far it is from its threshold."""

    alpha: float = 2.0

    def derivative(self, x: Tensor) -> Tensor:
        # one temporary, then in place: backward evaluates this on every saved potential
        return (math.pi / 2 * self.alpha * x).square_().add_(1).reciprocal_().mul_(self.alpha / 2)


@dataclass(frozen=True)
class Sigmoid(Surrogate):
    """spikingjelly's ``surrogate.Sigmoid``: S = sigmoid(alpha x), dS/dx = alpha S (1 - S)."""

    alpha: float = 4.0

    def derivative(self, x: Tensor) -> Tensor:
        sg = torch.sigmoid_(self.alpha * x)
        return sg.mul_(1 - sg).mul_(self.alpha)


# name -> (class, which of ``window`` / ``alpha`` sets its width)
SURROGATES: dict[str, tuple[type[Surrogate], str]] = {
    "rect": (OneSidedRectangle, "window"),
    "rect_symmetric": (Rectangle, "window"),
    "triangle": (Triangle, "window"),
    "atan": (ATan, "alpha"),
    "sigmoid": (Sigmoid, "alpha"),
}


def make_surrogate(name: str, window: float = 0.5, alpha: float | None = None) -> Surrogate:
    """The surrogate called ``name``; ``alpha=None`` takes spikingjelly's default for it."""
    if name not in SURROGATES:
        raise ValueError(f"surrogate must be one of {sorted(SURROGATES)}, got {name!r}")
    cls, width = SURROGATES[name]
    if width == "window":
        return cls(window=float(window))
    return cls() if alpha is None else cls(alpha=float(alpha))


class SurrogateSpike(torch.autograd.Function):
    """Heaviside spike H(x) with a surrogate gradient.

    forward:  s = 1[x >= 0]
    backward: ds/dx = surrogate.derivative(x)
    """

    @staticmethod
    def forward(ctx, x: Tensor, surrogate: Surrogate) -> Tensor:
        ctx.save_for_backward(x)
        ctx.surrogate = surrogate
        return (x >= 0).to(x.dtype)

    @staticmethod
    def backward(ctx, grad_spike: Tensor):
        (x,) = ctx.saved_tensors
        return grad_spike * ctx.surrogate.derivative(x), None
