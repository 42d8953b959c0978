r"""Reward networks for the driving section: ERFNet blocks and the three learners' models.

Blocks (Romera et al. 2018, "ERFNet: efficient residual factorized ConvNet for real-time semantic
segmentation"; the seed paper's appendix "Network Architecture For Carla Experiments"):

- :class:`DownsampleBlock` ``(in -> out)``: a 3x3 stride-2 convolution to ``out - in`` channels
  concatenated with a 2x2 max-pool of the input, batch norm, ReLU. Halves the side.
- :class:`NonBottleneck1d` ``(ch, dilation)``: the factorised residual block, conv 3x1, ReLU,
  conv 1x3, BN, ReLU, conv 3x1 (dilated), ReLU, conv 1x3 (dilated), BN, plus the identity, ReLU.
  Keeps the shape.
- :class:`UpsampleBlock` ``(in -> out)``: a 3x3 stride-2 transposed convolution (padding 1,
  output padding 1), BN, ReLU. Doubles the side.

The architecture (channel widths ``widths = (w0, w1, w2)``, default ``(16, 32, 64)``: small enough
for two CPU cores; the paper does not state its widths), for a ``S x S`` RGB image and a
``S/4 x S/4`` reward map (256 -> 64):

==============  ==========================================================  ==========
module          blocks                                                      output
==============  ==========================================================  ==========
root (encoder)  Downsample(3, w0), Downsample(w0, w1), NonBottleneck1d(w1)  w1 x S/4
rule            Downsample(w1, w2), NonBottleneck1d(w2, dilation 2)         w2 x S/8
manoeuvre       NonBottleneck1d(w2), Upsample(w2, w1)                       w1 x S/4
leaf            1x1 convolution w1 -> 1 (linear: a reward may be negative)  1 x S/4
==============  ==========================================================  ==========

The three learners run exactly these blocks on each image and differ only in what they share:

- ``chirl`` (:func:`chirl_reward`): a :class:`chirl.ModularReward` over the hierarchy
  ``rule -> manoeuvre`` built by :class:`ImageModuleFactory`. The encoder is shared by all eight
  contexts, a rule module by the four contexts of its rule, a manoeuvre module by the two of its
  manoeuvre, the leaf by all (eq. 4 of the seed paper).
- ``hirl`` (:func:`hirl_reward`): one whole network per context, nothing shared. It is the same
  :class:`chirl.ModularReward` code over a one-variable hierarchy whose eight values are the
  contexts; the root and the leaf pass their input through, and the variable's module holds the
  eight networks (:class:`HIRLModuleFactory`).
- ``deepirl`` (:class:`ContextChannelReward`): one network for all contexts, with the context as
  ``K = 8`` constant one-hot input channels (``3 + K`` input channels; Wulfmeier et al. 2017).
- ``constant`` (:class:`ConstantReward`): the reward map is identically 0 (the null row).

Images travel through :class:`chirl.ModularReward` as one feature row each: ``x`` of shape
``(B, 1, 3 S^2)``. Every module reshapes its rows to ``(B n, C, h, w)``, runs its blocks and
returns the flattened feature map ``(B, n, C h w)``. A per-value module applies the block set of
``value[b]`` to ``x[b]``: one convolution call per distinct value in the batch. ModularReward
looks for repeated root rows (``torch.unique`` over the batch's rows: 18 ms for 16 images of
256 x 256, about 3% of a training step on one core, measured) and finds none; the routing itself
adds nothing measurable to the convolutions.

Regularisation follows :mod:`chirl.baselines`: ``sum_kappa l1 |theta_kappa|_1 + l2/2
|theta_kappa|^2`` over the given contexts, ``theta_kappa`` the parameters that context's reward
depends on. Batch-norm affine parameters are parameters like any other; running statistics are
buffers and are not penalised.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import nn

from chirl._errors import ConfigError
from chirl._hierarchy import Context, ContextHierarchy
from chirl._reward import ModularReward, _seeded

__all__ = [
    "METHODS",
    "ConstantReward",
    "ContextChannelReward",
    "DownsampleBlock",
    "HIRLModuleFactory",
    "ImageModuleFactory",
    "ModularImageReward",
    "NonBottleneck1d",
    "RoadsReward",
    "UpsampleBlock",
    "build_reward",
    "chirl_reward",
    "hirl_reward",
    "roads_hierarchy",
]

#: the methods a reward can be built for (``build_reward``), learners first, then the null row
METHODS: tuple[str, ...] = ("chirl", "hirl", "deepirl", "constant")

DEFAULT_WIDTHS: tuple[int, int, int] = (16, 32, 64)

#: batch norm as in ERFNet (eps 1e-3)
_BN_EPS = 1e-3


def roads_hierarchy() -> ContextHierarchy:
    """Return the driving contexts: rule (RHT, LHT), then manoeuvre (LF, TL, TR, ST)."""
    return ContextHierarchy(
        {"rule": ["RHT", "LHT"], "manoeuvre": ["LF", "TL", "TR", "ST"]}, [("rule", "manoeuvre")]
    )


# ---- blocks ---------------------------------------------------------------------------------------
class DownsampleBlock(nn.Module):
    """ERFNet's downsampler: ``cat(conv3x3_s2(x), maxpool2x2(x))``, batch norm, ReLU.

    Parameters
    ----------
    in_channels : int
    out_channels : int
        More than ``in_channels``: the convolution makes the ``out - in`` new channels.

    Notes
    -----
    ``(N, in, H, W) -> (N, out, H/2, W/2)`` for even ``H``, ``W``.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        if not 0 < int(in_channels) < int(out_channels):
            raise ConfigError(
                f"DownsampleBlock needs 0 < in_channels < out_channels; got {in_channels} -> {out_channels}"
            )
        self.conv = nn.Conv2d(in_channels, out_channels - in_channels, 3, stride=2, padding=1, bias=True)
        self.pool = nn.MaxPool2d(2, stride=2)
        self.bn = nn.BatchNorm2d(out_channels, eps=_BN_EPS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, in, H, W) -> (N, out, H/2, W/2)``."""
        return torch.relu(self.bn(torch.cat([self.conv(x), self.pool(x)], 1)))


class NonBottleneck1d(nn.Module):
    """ERFNet's factorised residual block (two 3x1 and two 1x3 convolutions, identity shortcut).

    Parameters
    ----------
    channels : int
    dilation : int
        Dilation of the second pair of 1-D convolutions (1: none).

    Notes
    -----
    ``(N, C, H, W) -> (N, C, H, W)``. ERFNet's dropout is left out (rate 0 in its small blocks).
    """

    def __init__(self, channels: int, dilation: int = 1) -> None:
        super().__init__()
        if int(channels) < 1 or int(dilation) < 1:
            raise ConfigError(f"NonBottleneck1d needs channels, dilation >= 1; got {channels}, {dilation}")
        c, d = int(channels), int(dilation)
        self.conv3x1_1 = nn.Conv2d(c, c, (3, 1), padding=(1, 0), bias=True)
        self.conv1x3_1 = nn.Conv2d(c, c, (1, 3), padding=(0, 1), bias=True)
        self.bn1 = nn.BatchNorm2d(c, eps=_BN_EPS)
        self.conv3x1_2 = nn.Conv2d(c, c, (3, 1), padding=(d, 0), dilation=(d, 1), bias=True)
        self.conv1x3_2 = nn.Conv2d(c, c, (1, 3), padding=(0, d), dilation=(1, d), bias=True)
        self.bn2 = nn.BatchNorm2d(c, eps=_BN_EPS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, C, H, W) -> (N, C, H, W)``."""
        y = torch.relu(self.conv3x1_1(x))
        y = torch.relu(self.bn1(self.conv1x3_1(y)))
        y = torch.relu(self.conv3x1_2(y))
        y = self.bn2(self.conv1x3_2(y))
        return torch.relu(y + x)


class UpsampleBlock(nn.Module):
    """ERFNet's upsampler: 3x3 stride-2 transposed convolution, batch norm, ReLU.

    Parameters
    ----------
    in_channels, out_channels : int

    Notes
    -----
    ``(N, in, H, W) -> (N, out, 2H, 2W)``.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        if int(in_channels) < 1 or int(out_channels) < 1:
            raise ConfigError(f"UpsampleBlock needs positive channels; got {in_channels} -> {out_channels}")
        self.conv = nn.ConvTranspose2d(
            in_channels, out_channels, 3, stride=2, padding=1, output_padding=1, bias=True
        )
        self.bn = nn.BatchNorm2d(out_channels, eps=_BN_EPS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, in, H, W) -> (N, out, 2H, 2W)``."""
        return torch.relu(self.bn(self.conv(x)))


# ---- the stages of the architecture (module docstring's table) -------------------------------------
def _encoder(in_channels: int, widths: Sequence[int]) -> nn.Sequential:
    return nn.Sequential(
        DownsampleBlock(in_channels, widths[0]),
        DownsampleBlock(widths[0], widths[1]),
        NonBottleneck1d(widths[1]),
    )


def _rule_stage(widths: Sequence[int]) -> nn.Sequential:
    return nn.Sequential(DownsampleBlock(widths[1], widths[2]), NonBottleneck1d(widths[2], dilation=2))


def _manoeuvre_stage(widths: Sequence[int]) -> nn.Sequential:
    return nn.Sequential(NonBottleneck1d(widths[2]), UpsampleBlock(widths[2], widths[1]))


def _head(widths: Sequence[int]) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(widths[1], 1, 1, bias=True))


def _full_network(in_channels: int, widths: Sequence[int]) -> nn.Sequential:
    """Every stage in one network: ``(N, in, S, S) -> (N, 1, S/4, S/4)`` (HIRL's and DeepIRL's)."""
    return nn.Sequential(
        *_encoder(in_channels, widths), *_rule_stage(widths), *_manoeuvre_stage(widths), *_head(widths)
    )


def _check_widths(widths: Sequence[int]) -> tuple[int, int, int]:
    w = tuple(int(x) for x in widths)
    if len(w) != 3 or not 3 < w[0] < w[1] < w[2]:
        raise ConfigError(
            f"widths must be three increasing channel counts above 3, e.g. (16, 32, 64); got {widths!r}"
        )
    return (w[0], w[1], w[2])


def _check_image_size(image_size: int) -> int:
    s = int(image_size)
    if s < 8 or s % 8:
        raise ConfigError(f"image_size must be a multiple of 8 (three halvings); got {image_size!r}")
    return s


def _param_penalty(module: nn.Module, l1: float, l2: float) -> torch.Tensor:
    """``l1 |theta|_1 + l2/2 |theta|^2`` over the module's parameters (0 when it has none)."""
    total: torch.Tensor | None = None
    for p in module.parameters():
        term = l1 * p.abs().sum() + (0.5 * l2) * (p * p).sum()
        total = term if total is None else total + term
    return total if total is not None else torch.zeros(())


# ---- row modules for ModularReward ------------------------------------------------------------------
class ImageRows(nn.Module):
    """A :class:`chirl.ModuleFactory` module on images stored as rows, one block set per value.

    Called as ``module(x, value)``: ``x`` ``(B, n, C h w)``, each row a flattened ``(C, h, w)`` map,
    ``value`` ``(B,)`` long. Returns ``(B, n, C' h' w')``: block set ``value[b]`` on the rows of
    ``x[b]`` (one call per distinct value).

    Parameters
    ----------
    in_shape : tuple of int
        ``(C, h, w)`` of an input row.
    sets : sequence of nn.Module
        One block set per value, each ``(N, C, h, w) -> (N, C', h', w')``.
    """

    def __init__(self, in_shape: tuple[int, int, int], sets: Sequence[nn.Module]) -> None:
        super().__init__()
        if not sets:
            raise ConfigError("ImageRows needs at least one block set")
        self.in_shape = tuple(int(s) for s in in_shape)
        self.sets = nn.ModuleList(sets)

    @property
    def n_values(self) -> int:
        """Number of block sets."""
        return len(self.sets)

    def forward(self, x: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        """``(B, n, C h w) -> (B, n, C' h' w')`` with set ``value[b]`` on ``x[b]``."""
        b, n = x.shape[0], x.shape[1]
        if len(self.sets) == 1:
            y = self.sets[0](x.reshape(b * n, *self.in_shape))
            return y.reshape(b, n, -1)
        if value.shape[0] != b:
            raise ConfigError(f"value must have shape ({b},); got {tuple(value.shape)}")
        pieces, order = [], []
        for v in torch.unique(value).tolist():
            sel = torch.nonzero(value == v).squeeze(1)
            xs = x.index_select(0, sel).reshape(sel.shape[0] * n, *self.in_shape)
            pieces.append(self.sets[int(v)](xs).reshape(sel.shape[0], n, -1))
            order.append(sel)
        if len(pieces) == 1:
            return pieces[0]
        inverse = torch.argsort(torch.cat(order))
        return torch.cat(pieces, 0).index_select(0, inverse)

    def penalty(self, counts: torch.Tensor, l1: float, l2: float) -> torch.Tensor:
        """``sum_v counts[v] (l1 |theta_v|_1 + l2/2 |theta_v|^2)``; ``counts`` ``(n_values,)``."""
        total = torch.zeros((), dtype=counts.dtype, device=counts.device)
        for v, c in enumerate(counts.tolist()):
            if c:
                total = total + c * _param_penalty(self.sets[v], l1, l2)
        return total


class _Passthrough(nn.Module):
    """A parameter-free node module that returns its rows unchanged (HIRL's root and leaf)."""

    def forward(self, x: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        """``(B, n, d) -> (B, n, d)``."""
        return x

    def penalty(self, counts: torch.Tensor, l1: float, l2: float) -> torch.Tensor:
        """Zero: no parameters."""
        return torch.zeros((), dtype=counts.dtype, device=counts.device)


class ImageModuleFactory:
    """:class:`chirl.ModuleFactory` of CHIRL's image modules over ``rule -> manoeuvre``.

    Builds ``root`` (the encoder), ``rule`` and ``manoeuvre`` (one block set per value) and
    ``leaf:manoeuvre`` (the 1x1 reward head), as in the module docstring's table.

    Parameters
    ----------
    image_size : int
        Side ``S`` of the input image (a multiple of 8); the reward map is ``S/4 x S/4``.
    widths : tuple of int
        Channel widths ``(w0, w1, w2)``.
    in_channels : int
        Image channels (3: RGB).
    """

    def __init__(
        self, *, image_size: int = 256, widths: Sequence[int] = DEFAULT_WIDTHS, in_channels: int = 3
    ) -> None:
        self.image_size = _check_image_size(image_size)
        self.widths = _check_widths(widths)
        self.in_channels = int(in_channels)

    def __call__(
        self, name: str, *, n_values: int, in_features: int, out_features: int, final: bool
    ) -> nn.Module:
        """Build the module of node ``name`` (``root``, ``rule``, ``manoeuvre``, ``leaf:manoeuvre``)."""
        s, w = self.image_size, self.widths
        stages: dict[str, tuple[tuple[int, int, int], Callable[[], nn.Module]]] = {
            "root": ((self.in_channels, s, s), lambda: _encoder(self.in_channels, w)),
            "rule": ((w[1], s // 4, s // 4), lambda: _rule_stage(w)),
            "manoeuvre": ((w[2], s // 8, s // 8), lambda: _manoeuvre_stage(w)),
            "leaf:manoeuvre": ((w[1], s // 4, s // 4), lambda: _head(w)),
        }
        if name not in stages:
            raise ConfigError(f"ImageModuleFactory builds {', '.join(stages)}; got node {name!r}")
        shape, build = stages[name]
        if name == "root" and in_features != shape[0] * shape[1] * shape[2]:
            raise ConfigError(
                f"the root takes images of {shape} flattened ({shape[0] * shape[1] * shape[2]} features); "
                f"got in_features={in_features}"
            )
        return ImageRows(shape, [build() for _ in range(int(n_values))])


class HIRLModuleFactory:
    """:class:`chirl.ModuleFactory` of HIRL: root and leaf pass through, the variable holds whole networks.

    Parameters
    ----------
    image_size, widths, in_channels
        As for :class:`ImageModuleFactory`.
    """

    def __init__(
        self, *, image_size: int = 256, widths: Sequence[int] = DEFAULT_WIDTHS, in_channels: int = 3
    ) -> None:
        self.image_size = _check_image_size(image_size)
        self.widths = _check_widths(widths)
        self.in_channels = int(in_channels)

    def __call__(
        self, name: str, *, n_values: int, in_features: int, out_features: int, final: bool
    ) -> nn.Module:
        """Build the node's module: a pass-through for ``root`` and ``leaf:*``, else the networks."""
        if name == "root" or name.startswith("leaf:"):
            return _Passthrough()
        s = self.image_size
        shape = (self.in_channels, s, s)
        return ImageRows(shape, [_full_network(self.in_channels, self.widths) for _ in range(int(n_values))])


# ---- the reward models the trainer uses ---------------------------------------------------------------
class RoadsReward(nn.Module):
    """Base class of the driving reward models: images and contexts to reward maps.

    Subclasses implement :meth:`forward` and :meth:`penalty`; :meth:`config` names the model for
    saving (``method``, ``image_size``, ``widths``), so :func:`build_reward` rebuilds it.
    """

    method: str = ""

    def __init__(self, hierarchy: ContextHierarchy, *, image_size: int, widths: Sequence[int]) -> None:
        super().__init__()
        self.hierarchy = hierarchy
        self.image_size = _check_image_size(image_size)
        self.widths = _check_widths(widths)

    @property
    def grid(self) -> int:
        """Side of the reward map (``image_size // 4``)."""
        return self.image_size // 4

    def config(self) -> dict[str, Any]:
        """Keyword arguments of :func:`build_reward` that rebuild this model (JSON-serialisable)."""
        return {"method": self.method, "image_size": self.image_size, "widths": list(self.widths)}

    def forward(self, images: torch.Tensor, contexts: Sequence[Context]) -> torch.Tensor:
        """Reward maps ``(B, S/4, S/4)`` of images ``(B, 3, S, S)`` (floats in [0, 1]), one context each."""
        raise NotImplementedError

    def penalty(self, contexts: Sequence[Context], l1: float, l2: float) -> torch.Tensor:
        """``sum_kappa l1 |theta_kappa|_1 + l2/2 |theta_kappa|^2`` over ``contexts``."""
        raise NotImplementedError

    def _check_images(self, images: torch.Tensor, contexts: Sequence[Context], channels: int = 3) -> None:
        s = self.image_size
        if images.dim() != 4 or tuple(images.shape[1:]) != (channels, s, s):
            raise ConfigError(f"images must have shape (B, {channels}, {s}, {s}); got {tuple(images.shape)}")
        if len(contexts) != images.shape[0]:
            raise ConfigError(f"one context per image: {images.shape[0]} images, {len(contexts)} contexts")


class ModularImageReward(RoadsReward):
    """A :class:`chirl.ModularReward` on images: CHIRL's model, and HIRL's over a one-variable hierarchy.

    Parameters
    ----------
    hierarchy : ContextHierarchy
        The contexts of the data (:func:`roads_hierarchy`).
    method : str
        ``"chirl"`` (modules along ``rule -> manoeuvre``) or ``"hirl"`` (a network per context).
    image_size : int
    widths : tuple of int
    seed : int, optional
        Seeds the initialisation (the global RNG is untouched).
    """

    def __init__(
        self,
        hierarchy: ContextHierarchy,
        method: str = "chirl",
        *,
        image_size: int = 256,
        widths: Sequence[int] = DEFAULT_WIDTHS,
        seed: int | None = None,
    ) -> None:
        super().__init__(hierarchy, image_size=image_size, widths=widths)
        s = self.image_size
        factory: ImageModuleFactory | HIRLModuleFactory
        if method == "chirl":
            self.net_hierarchy = hierarchy
            factory = ImageModuleFactory(image_size=s, widths=self.widths)
        elif method == "hirl":
            # one variable whose values are the contexts: its module holds one network per context
            self.net_hierarchy = ContextHierarchy({"context": [str(i) for i in range(hierarchy.n_contexts)]})
            factory = HIRLModuleFactory(image_size=s, widths=self.widths)
        else:
            raise ConfigError(f"ModularImageReward builds 'chirl' or 'hirl'; got {method!r}")
        self.method = method
        # image rows never repeat: no distinct-row search (it would sort every batch, and keep
        # the last 16 batches, 200 MB, to look them up again)
        self.net = ModularReward(
            self.net_hierarchy, 3 * s * s, factory=factory, device="cpu", seed=seed, distinct_rows=False
        )

    def _net_contexts(self, contexts: Sequence[Context]) -> list[Context]:
        if self.method == "chirl":
            return [self.hierarchy.context(c) for c in contexts]
        return [self.net_hierarchy.context((("context", str(self.hierarchy.index(c))),)) for c in contexts]

    def forward(self, images: torch.Tensor, contexts: Sequence[Context]) -> torch.Tensor:
        """Reward maps ``(B, S/4, S/4)`` of images ``(B, 3, S, S)``, one context each."""
        self._check_images(images, contexts)
        b, g = images.shape[0], self.grid
        rows = images.reshape(b, 1, -1)  # one feature row per image
        out = self.net.forward_groups([(rows, self._net_contexts(contexts))])[0]  # (B, 1, g*g)
        return out.reshape(b, g, g)

    def penalty(self, contexts: Sequence[Context], l1: float, l2: float) -> torch.Tensor:
        """:meth:`chirl.ModularReward.penalty` over the contexts' paths."""
        return self.net.penalty(self._net_contexts(contexts), l1, l2)


def chirl_reward(
    hierarchy: ContextHierarchy | None = None,
    *,
    image_size: int = 256,
    widths: Sequence[int] = DEFAULT_WIDTHS,
    seed: int | None = None,
) -> ModularImageReward:
    """Return CHIRL's model: ERFNet modules composed along ``rule -> manoeuvre``."""
    return ModularImageReward(
        hierarchy or roads_hierarchy(), "chirl", image_size=image_size, widths=widths, seed=seed
    )


def hirl_reward(
    hierarchy: ContextHierarchy | None = None,
    *,
    image_size: int = 256,
    widths: Sequence[int] = DEFAULT_WIDTHS,
    seed: int | None = None,
) -> ModularImageReward:
    """Return HIRL's model: one whole network per context, nothing shared."""
    return ModularImageReward(
        hierarchy or roads_hierarchy(), "hirl", image_size=image_size, widths=widths, seed=seed
    )


class ContextChannelReward(RoadsReward):
    """DeepIRL's model: one network on the image plus ``K`` constant one-hot context channels.

    Parameters
    ----------
    hierarchy : ContextHierarchy
    image_size : int
    widths : tuple of int
    seed : int, optional
        Seeds the initialisation (the global RNG is untouched).
    """

    method = "deepirl"

    def __init__(
        self,
        hierarchy: ContextHierarchy,
        *,
        image_size: int = 256,
        widths: Sequence[int] = DEFAULT_WIDTHS,
        seed: int | None = None,
    ) -> None:
        super().__init__(hierarchy, image_size=image_size, widths=widths)
        self.n_contexts = hierarchy.n_contexts
        with _seeded(seed):
            self.net = _full_network(3 + self.n_contexts, self.widths)

    def forward(self, images: torch.Tensor, contexts: Sequence[Context]) -> torch.Tensor:
        """Reward maps ``(B, S/4, S/4)`` of images ``(B, 3, S, S)``, one context each."""
        self._check_images(images, contexts)
        b, s = images.shape[0], self.image_size
        idx = torch.as_tensor([self.hierarchy.index(c) for c in contexts], dtype=torch.long)
        idx = idx.to(images.device)
        onehot = torch.zeros(b, self.n_contexts, dtype=images.dtype, device=images.device)
        onehot.scatter_(1, idx[:, None], 1.0)
        x = torch.cat([images, onehot[:, :, None, None].expand(b, self.n_contexts, s, s)], 1)
        return self.net(x).reshape(b, self.grid, self.grid)

    def penalty(self, contexts: Sequence[Context], l1: float, l2: float) -> torch.Tensor:
        """Every parameter counts once for each context (all of them share the network)."""
        return len(contexts) * _param_penalty(self.net, l1, l2)


class ConstantReward(RoadsReward):
    """The null row: the reward map is identically 0 (no parameters, no training).

    Parameters
    ----------
    hierarchy : ContextHierarchy
    image_size : int
    widths : tuple of int
        Recorded only (nothing is built).
    seed : int, optional
        Ignored.
    """

    method = "constant"

    def __init__(
        self,
        hierarchy: ContextHierarchy,
        *,
        image_size: int = 256,
        widths: Sequence[int] = DEFAULT_WIDTHS,
        seed: int | None = None,
    ) -> None:
        super().__init__(hierarchy, image_size=image_size, widths=widths)

    def forward(self, images: torch.Tensor, contexts: Sequence[Context]) -> torch.Tensor:
        """Zeros ``(B, S/4, S/4)``."""
        self._check_images(images, contexts)
        return torch.zeros(images.shape[0], self.grid, self.grid, dtype=images.dtype, device=images.device)

    def penalty(self, contexts: Sequence[Context], l1: float, l2: float) -> torch.Tensor:
        """Zero."""
        return torch.zeros(())


def build_reward(
    method: str,
    hierarchy: ContextHierarchy | None = None,
    *,
    image_size: int = 256,
    widths: Sequence[int] = DEFAULT_WIDTHS,
    seed: int | None = None,
) -> RoadsReward:
    """Build the reward model of ``method`` (one of :data:`METHODS`).

    Parameters
    ----------
    method : str
        ``chirl``, ``hirl``, ``deepirl`` or ``constant``.
    hierarchy : ContextHierarchy, optional
        Default :func:`roads_hierarchy`.
    image_size : int
        Input side ``S``; the reward map is ``S/4 x S/4``.
    widths : tuple of int
        Channel widths ``(w0, w1, w2)``.
    seed : int, optional
        Initialisation seed.

    Returns
    -------
    RoadsReward
    """
    h = hierarchy or roads_hierarchy()
    if method in ("chirl", "hirl"):
        return ModularImageReward(h, method, image_size=image_size, widths=widths, seed=seed)
    if method == "deepirl":
        return ContextChannelReward(h, image_size=image_size, widths=widths, seed=seed)
    if method == "constant":
        return ConstantReward(h, image_size=image_size, widths=widths, seed=seed)
    raise ConfigError(f"unknown method {method!r}; methods: {', '.join(METHODS)}")
