"""The compositional network: 16 modules chained obstacle → object → objective → robot.

Each axis has four modules of equal shape; a row goes through the module of its task's element,
picked by the argmax of that axis' one-hot block. A module's first `interface_depth` layers see
only its own observation block; the next layer sees the previous module's output concatenated
before those features (composuite.md §7.1). The robot module ends in the output layer.

Mixed-task batches run without a loop over rows: the four modules of an axis are stacked into
(4, in, out) weights, rows are gathered into a padded (4, rows, in) tensor grouped by module, and
each layer is one batched matmul. Routing (the grouping) depends only on the one-hot ids: it is
computed once per forward for all four axes, or once per batch for every network of an update
inside `shared_routing`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Any, cast

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from compo_offline.tasks import COMPOSITIONAL_CHAIN, ObservationLayout, observation_layout

# Observation block each module reads (the robot module also gets the action, for critics).
MODULE_INPUTS = {
    "obstacle": "obstacle-state",
    "object": "object-state",
    "objective": "goal-state",
    "robot": "robot0_proprio-state",
}
# ReLU in place: the layers' backward passes do not need their outputs (8-12% of an IQL step).
ACTIVATIONS: dict[str, Callable[[], nn.Module]] = {
    "relu": functools.partial(nn.ReLU, inplace=True),
    "tanh": nn.Tanh,
    "identity": nn.Identity,
}
BF16_WIDTH_MULTIPLE = 32  # oneDNN rebuilds bf16 kernels for every new shape: keep widths few
INITS = ("rlkit", "torch")


@dataclass(frozen=True)
class ModuleSpec:
    """Layer widths of one module type and where the previous module's output joins."""

    hidden: Sequence[int]
    interface_depth: int


@dataclass(frozen=True)
class Routing:
    """Where each row goes for one axis: padded row indices per module and their inverse."""

    # (4, rows_max) indices into the batch. Padding slots point at row 0: their outputs are never
    # read back, so their gradients are exact zeros, and no zero row is appended to every input.
    padded: torch.Tensor
    module: torch.Tensor  # (B,) module of each row
    slot: torch.Tensor  # (B,) position of each row within its module's group

    @functools.cached_property
    def unpadded(self) -> torch.Tensor:
        """(B,) each row's index in the flattened (4 · rows_max) padded layout."""
        return self.module * self.padded.shape[1] + self.slot

    @functools.cached_property
    def padded_to_end(self) -> torch.Tensor:
        """`padded` flattened, with the padding slots pointing at row B instead of row 0."""
        flat = torch.full_like(self.padded.flatten(), self.module.shape[0])
        return flat.index_copy_(0, self.unpadded, self.padded.flatten()[self.unpadded])

    def group(self, rows: torch.Tensor) -> torch.Tensor:
        """(B, d) rows → (4, rows_max, d) grouped by module (padding slots copy row 0)."""
        grouped = select_rows(rows, self.padded.flatten(), self.unpadded, False)
        return grouped.view(*self.padded.shape, -1)

    def ungroup(self, grouped: torch.Tensor) -> torch.Tensor:
        """(4, rows_max, d) grouped rows → (B, d) in batch order; the padding slots are dropped."""
        has_padding = self.padded.numel() > self.module.shape[0]
        return select_rows(grouped.flatten(0, 1), self.unpadded, self.padded_to_end, has_padding)

    @staticmethod
    def from_one_hot(one_hot: torch.Tensor) -> Routing:
        """Group the rows of a batch by the argmax of their (B, 4) one-hot block."""
        return _group_rows(one_hot.argmax(dim=1).unsqueeze(0), one_hot.shape[1])[0]

    def tiled(self, copies: int) -> Routing:
        """The routing of `copies` copies of the batch stacked: row c·B + b is row b of copy c.

        Each module's group is its group in every copy in turn, so padding stays in proportion.
        """
        batch, width = self.module.shape[0], self.padded.shape[1]
        shift = torch.arange(copies, device=self.padded.device)
        padded = self.padded.unsqueeze(1) + shift.view(1, -1, 1) * batch
        slot = self.slot.unsqueeze(0) + shift.unsqueeze(1) * width
        return Routing(padded.flatten(1), self.module.repeat(copies), slot.flatten())


class _SelectRows(torch.autograd.Function):
    """`rows.index_select(0, index)`, whose backward is an `index_select` too.

    For gathers where each input row is read by at most one output row that matters (the others
    are padding, whose outputs are never read back, so their gradients are exact zeros):
    `inverse[j]` is the output row that reads input row j, or len(output) where none does (then
    `inverse_has_end`, and row j's gradient is zero). On CPU this is 4-5x faster than advanced
    indexing and its scatter-add backward.
    """

    @staticmethod
    def forward(
        rows: torch.Tensor, index: torch.Tensor, inverse: torch.Tensor, inverse_has_end: bool
    ) -> torch.Tensor:
        return rows.index_select(0, index)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Any) -> None:
        ctx.index, ctx.inverse, ctx.inverse_has_end = inputs[1:]

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        if ctx.inverse_has_end:
            grad = torch.cat([grad, grad.new_zeros(1, *grad.shape[1:])])
        return grad.index_select(0, ctx.inverse), None, None, None


def select_rows(
    rows: torch.Tensor, index: torch.Tensor, inverse: torch.Tensor, inverse_has_end: bool
) -> torch.Tensor:
    """Rows `index` of `rows`, differentiable through `inverse` (see `_SelectRows`)."""
    if not (rows.requires_grad and torch.is_grad_enabled()):
        # no gradient to route: the plain gather, without an autograd Function's per-call
        # overhead (a PPO rollout makes four such calls a step)
        return rows.index_select(0, index)
    return cast(torch.Tensor, _SelectRows.apply(rows, index, inverse, inverse_has_end))


def _group_rows(modules: torch.Tensor, n: int) -> list[Routing]:
    """The Routing of each row of `modules` ((axes, B) module indices in [0, n)).

    All axes at once, so that sizing the padded groups costs one device-to-host copy per batch.
    """
    axes, batch = modules.shape
    device = modules.device
    offsets = torch.arange(axes, device=device).unsqueeze(1) * n
    counts = torch.bincount((modules + offsets).flatten(), minlength=axes * n).view(axes, n)
    widths = counts.max(dim=1).values.tolist() if batch else [0] * axes  # the one host sync
    if torch.is_autocast_enabled(device.type):
        widths = [-(-w // BF16_WIDTH_MULTIPLE) * BF16_WIDTH_MULTIPLE for w in widths]
    order = torch.argsort(modules, dim=1, stable=True)
    sorted_module = modules.gather(1, order)
    starts = torch.cumsum(counts, 1) - counts
    slot_sorted = torch.arange(batch, device=device) - starts.gather(1, sorted_module)
    slot = torch.empty_like(modules).scatter_(1, order, slot_sorted)
    out = []
    for a, width in enumerate(widths):
        padded = torch.zeros((n, width), dtype=torch.long, device=device)
        padded[sorted_module[a], slot_sorted[a]] = order[a]
        out.append(Routing(padded, modules[a], slot[a]))
    return out


@dataclass(frozen=True)
class Routes:
    """The Routing of every axis for one batch; it depends only on the rows' one-hot task ids."""

    axes: Mapping[str, Routing]

    @staticmethod
    def of(obs: torch.Tensor, layout: ObservationLayout) -> Routes:
        """Route the (B, dim) observations `obs` laid out as `layout`."""
        blocks = [obs[:, layout.one_hot_slice(axis)] for axis in COMPOSITIONAL_CHAIN]
        modules = torch.stack([block.argmax(dim=1) for block in blocks])
        routings = _group_rows(modules, blocks[0].shape[1])
        return Routes(dict(zip(COMPOSITIONAL_CHAIN, routings, strict=True)))


class _RouteCache:
    """The routes computed inside one `shared_routing` block, by observation tensor.

    It holds the tensors, so none is freed and its id reused while the block runs; an entry is
    used only for the same tensor object, unmodified (`_version`), layout and autocast state.
    """

    def __init__(self, same_tasks: Sequence[torch.Tensor]) -> None:
        self.same_tasks = tuple(same_tasks)
        self._entries: list[tuple[torch.Tensor, int, ObservationLayout, bool, Routes]] = []

    def routes(self, obs: torch.Tensor, layout: ObservationLayout) -> Routes:
        autocast = torch.is_autocast_enabled(obs.device.type)
        for tensor, version, known_layout, known_autocast, routes in self._entries:
            if (tensor is obs and version == obs._version and known_layout == layout
                    and known_autocast == autocast):  # fmt: skip
                return routes
        routes = Routes.of(obs, layout)
        group = self.same_tasks if any(obs is t for t in self.same_tasks) else (obs,)
        self._entries += [(t, t._version, layout, autocast, routes) for t in group]
        return routes


_ACTIVE_CACHE: ContextVar[_RouteCache | None] = ContextVar("compositional_routes", default=None)


@contextmanager
def shared_routing(*same_tasks: torch.Tensor) -> Iterator[None]:
    """Inside, every compositional network routes each observation tensor once, not per call.

    Wrap one update: its actor, critics and value networks then share the routing of the
    batch's observations. `same_tasks` names tensors whose rows hold the same tasks row by row
    (a batch's observations and next observations): they share a single routing. Outputs are
    bit-identical to routing per call.
    """
    token = _ACTIVE_CACHE.set(_RouteCache(same_tasks))
    try:
        yield
    finally:
        _ACTIVE_CACHE.reset(token)


class StackedLinear(nn.Module):
    """`n` linear layers of the same shape applied to a (n, rows, in) tensor in one bmm."""

    def __init__(self, n: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(n, out_features))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight)


class ModuleStack(nn.Module):
    """The four modules of one axis: pre layers on the own input, then the interface and post."""

    def __init__(
        self,
        n: int,
        own_dim: int,
        prev_dim: int,
        sizes: Sequence[int],
        depth: int,
        act: Callable[[], nn.Module],
    ) -> None:
        super().__init__()
        first = max(depth, 0)
        self.pre = nn.ModuleList(StackedLinear(n, sizes[i], sizes[i + 1]) for i in range(first))
        self.post = nn.ModuleList(
            StackedLinear(n, prev_dim + sizes[first] if i == first else sizes[i], sizes[i + 1])
            for i in range(first, len(sizes) - 1)
        )
        self.act = act()
        assert sizes[0] == own_dim

    def forward(
        self, own: torch.Tensor, prev: torch.Tensor | None, output_act: nn.Module | None
    ) -> torch.Tensor:
        x = own
        for layer in self.pre:
            x = self.act(layer(x))
        if prev is not None:
            x = torch.cat([prev, x], dim=-1)  # previous module's output first
        for i, layer in enumerate(self.post):
            last = i == len(self.post) - 1
            x = layer(x)
            x = output_act(x) if (last and output_act is not None) else self.act(x)
        return x


class CompositionalNetwork(nn.Module):
    """Maps 93-dim observations (and actions, for critics) to `out_dim` through the module chain."""

    def __init__(
        self,
        out_dim: int,
        modules: Mapping[str, ModuleSpec],
        *,
        action_dim: int = 0,
        activation: str = "relu",
        output_activation: str = "identity",
        init: str = "rlkit",
        layout: ObservationLayout | None = None,
    ) -> None:
        super().__init__()
        if set(modules) != set(COMPOSITIONAL_CHAIN):
            raise ValueError(f"modules must be exactly {', '.join(COMPOSITIONAL_CHAIN)}")
        if init not in INITS:
            raise ValueError(f"init={init!r}; valid: {', '.join(INITS)}")
        self.layout = layout or observation_layout(True)
        self.action_dim = action_dim
        act = ACTIVATIONS[activation]
        self.output_act = ACTIVATIONS[output_activation]()
        self.stacks = nn.ModuleDict()
        prev_dim = 0
        for axis in COMPOSITIONAL_CHAIN:
            block = self.layout.groups[MODULE_INPUTS[axis]]
            own_dim = block.stop - block.start + (action_dim if axis == "robot" else 0)
            spec = modules[axis]
            sizes = [own_dim, *spec.hidden] + ([out_dim] if axis == "robot" else [])
            self.stacks[axis] = ModuleStack(4, own_dim, prev_dim, sizes, spec.interface_depth, act)
            prev_dim = sizes[-1]
        self.out_dim = out_dim
        self.reset_parameters(init)

    def reset_parameters(self, init: str) -> None:
        """rlkit: hidden weights U(±1/√out_features) (the paper code's fan), biases 0.1, last layer
        U(±3e-3); torch: PyTorch's Linear default for every layer."""
        stacks = [self.stack(axis) for axis in COMPOSITIONAL_CHAIN]
        layers = [layer for stack in stacks for layer in [*stack.pre, *stack.post]]
        for i, layer in enumerate(layers):
            weight, bias = layer.weight, layer.bias
            fan_in, fan_out = weight.shape[1], weight.shape[2]
            with torch.no_grad():
                if init == "torch":
                    bound = 1.0 / math.sqrt(fan_in)
                    weight.uniform_(-bound, bound)
                    bias.uniform_(-bound, bound)
                elif i == len(layers) - 1:
                    weight.uniform_(-3e-3, 3e-3)
                    bias.uniform_(-3e-3, 3e-3)
                else:
                    bound = 1.0 / math.sqrt(fan_out)
                    weight.uniform_(-bound, bound)
                    bias.fill_(0.1)

    def stack(self, axis: str) -> ModuleStack:
        """The four modules of `axis`."""
        return cast(ModuleStack, self.stacks[axis])

    def forward(self, obs: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 93) observations [and (B, action_dim) actions] → (B, out_dim)."""
        return self._axes(obs, self._routes(obs).axes, COMPOSITIONAL_CHAIN, None, action)

    def forward_action_sets(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """A critic at M action sets: (B, 93) observations, (M, B, action_dim) → (M, B, out_dim).

        Only the robot module reads the action, so the modules before it run once per state,
        not once per set; the robot module runs on the M·B rows.
        """
        sets, size, action_dim = actions.shape
        routings = self._routes(obs).axes
        *before, last = COMPOSITIONAL_CHAIN
        prev = self._axes(obs, routings, before, None, None)
        return self._axes(
            obs.repeat(sets, 1),
            {last: routings[last].tiled(sets)},
            [last],
            prev.repeat(sets, 1),
            actions.reshape(sets * size, action_dim),
        ).view(sets, size, -1)

    def _routes(self, obs: torch.Tensor) -> Routes:
        cache = _ACTIVE_CACHE.get()
        return Routes.of(obs, self.layout) if cache is None else cache.routes(obs, self.layout)

    def _axes(
        self,
        obs: torch.Tensor,
        routings: Mapping[str, Routing],
        axes: Sequence[str],
        prev: torch.Tensor | None,
        action: torch.Tensor | None,
    ) -> torch.Tensor:
        """The modules of `axes` in chain order, from the output `prev` of the axis before."""
        for axis in axes:
            own = obs[:, self.layout.groups[MODULE_INPUTS[axis]]]
            if axis == "robot" and self.action_dim:
                assert action is not None, "this network needs an action"
                own = torch.cat([own, action], dim=-1)
            output_act = self.output_act if axis == "robot" else None
            prev = self._route(self.stack(axis), routings[axis], own, prev, output_act)
        assert prev is not None
        return prev

    @staticmethod
    def _route(
        stack: ModuleStack,
        routing: Routing,
        own: torch.Tensor,
        prev: torch.Tensor | None,
        output_act: nn.Module | None,
    ) -> torch.Tensor:
        grouped_prev = None if prev is None else routing.group(prev)
        return routing.ungroup(stack(routing.group(own), grouped_prev, output_act))
