"""The compositional network: 16 modules chained obstacle → object → objective → robot.

Each axis has four modules of equal shape; a row goes through the module of its task's element,
picked by the argmax of that axis' one-hot block. A module's first `interface_depth` layers see
only its own observation block; the next layer sees the previous module's output concatenated
before those features (composuite.md §7.1). The robot module ends in the output layer.

Mixed-task batches run without a loop over rows: the four modules of an axis are stacked into
(4, in, out) weights, rows are gathered into a padded (4, rows, in) tensor grouped by module, and
each layer is one batched matmul. Routing is computed once per forward from the one-hot ids.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import cast

import torch
from torch import nn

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

    padded: torch.Tensor  # (4, rows_max) indices into the batch; padding points at row B
    module: torch.Tensor  # (B,) module of each row
    slot: torch.Tensor  # (B,) position of each row within its module's group

    @staticmethod
    def from_one_hot(one_hot: torch.Tensor) -> Routing:
        """Group the rows of a batch by the argmax of their (B, 4) one-hot block."""
        module = one_hot.argmax(dim=1)
        batch = module.shape[0]
        counts = torch.bincount(module, minlength=one_hot.shape[1])
        order = torch.argsort(module, stable=True)
        starts = torch.cumsum(counts, 0) - counts
        sorted_module = module[order]
        slot_sorted = torch.arange(batch, device=module.device) - starts[sorted_module]
        width = int(counts.max()) if batch else 0
        if torch.is_autocast_enabled("cpu"):
            width = -(-width // BF16_WIDTH_MULTIPLE) * BF16_WIDTH_MULTIPLE
        padded = torch.full(
            (one_hot.shape[1], width), batch, dtype=torch.long, device=module.device
        )
        padded[sorted_module, slot_sorted] = order
        slot = torch.empty_like(module)
        slot[order] = slot_sorted
        return Routing(padded, module, slot)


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
        prev: torch.Tensor | None = None
        for axis in COMPOSITIONAL_CHAIN:
            routing = Routing.from_one_hot(obs[:, self.layout.one_hot_slice(axis)])
            own = obs[:, self.layout.groups[MODULE_INPUTS[axis]]]
            if axis == "robot" and self.action_dim:
                assert action is not None, "this network needs an action"
                own = torch.cat([own, action], dim=-1)
            output_act = self.output_act if axis == "robot" else None
            prev = self._route(self.stack(axis), routing, own, prev, output_act)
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
        def gather(x: torch.Tensor) -> torch.Tensor:
            padded_rows = torch.cat([x, x.new_zeros(1, x.shape[1])])  # row B: padding
            return padded_rows[routing.padded]

        out = stack(gather(own), None if prev is None else gather(prev), output_act)
        return out[routing.module, routing.slot]
