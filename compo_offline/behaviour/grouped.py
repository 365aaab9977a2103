"""Networks evaluated many times on one batch: the rows are grouped by module once.

PPO calls its actor and critic hundreds of times on the same observations: every update
iteration on one epoch's rows, every rollout step on the same envs (whose tasks never change).
`GroupedBatch` does the compositional network's routing once for such a batch, gathers each
axis' own input once, and keeps only the modules its tasks use. `CompositionalNetwork.forward`
routes on every call and pads every axis to its four modules, so a task set that shares one
robot, object and obstacle computes four times its rows on those axes (one task per process,
as the original runs it: four times on every axis).

`_present_modules` is `ModuleStack.forward` on the stacked weights' rows of the present modules;
the tests hold the two equal.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
from torch import nn

from compo_offline.networks.compositional import (
    MODULE_INPUTS,
    CompositionalNetwork,
    ModuleStack,
    StackedLinear,
    select_rows,
)
from compo_offline.tasks import COMPOSITIONAL_CHAIN, ObservationLayout


@dataclass(frozen=True)
class _AxisGroups:
    """One axis: the modules present, each one's rows (padded), and where each row landed."""

    modules: slice | torch.Tensor  # the present modules: a slice (a view) when consecutive
    gather: torch.Tensor  # (k, width) batch row of each slot; padding points at row B
    flat: torch.Tensor  # (B,) slot of each row in the (k * width) grouped rows
    padded: bool  # some slot is padding (the modules' row counts differ)

    @staticmethod
    def from_one_hot(one_hot: torch.Tensor) -> _AxisGroups:
        module = one_hot.argmax(dim=1)
        rows, n_modules = module.shape[0], one_hot.shape[1]
        counts = torch.bincount(module, minlength=n_modules)
        modules = torch.nonzero(counts).squeeze(1)
        position = torch.full((n_modules,), -1, dtype=torch.long, device=module.device)
        position[modules] = torch.arange(len(modules), device=module.device)
        order = torch.argsort(module, stable=True)
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.empty_like(module)
        slot[order] = torch.arange(rows, device=module.device) - starts[module[order]]
        width = int(counts.max()) if rows else 0
        flat = position[module] * width + slot
        gather = torch.full((len(modules), width), rows, dtype=torch.long, device=module.device)
        gather.view(-1)[flat] = torch.arange(rows, device=module.device)
        present = [int(m) for m in modules]
        consecutive = present == list(range(present[0], present[-1] + 1)) if present else True
        chosen = slice(present[0], present[-1] + 1) if present and consecutive else modules
        return _AxisGroups(chosen, gather, flat, gather.numel() > rows)


@dataclass(frozen=True)
class _Link:
    """A `select_rows` of grouped rows: the rows it reads, and its inverse for the gradient."""

    index: torch.Tensor
    inverse: torch.Tensor
    inverse_has_end: bool

    def __call__(self, rows: torch.Tensor) -> torch.Tensor:
        return select_rows(rows, self.index, self.inverse, self.inverse_has_end)


@dataclass(frozen=True)
class Groups:
    """The grouping of a batch's rows by module on every axis, and how the axes link up."""

    axes: list[_AxisGroups]
    links: list[_Link]  # axis a's slots read from axis a-1's grouped output (a >= 1)
    ungroup: _Link  # the robot axis' grouped output back in batch order

    @staticmethod
    def of(obs: torch.Tensor, layout: ObservationLayout) -> Groups:
        """Group the rows of `obs` by the one-hot ids of every axis."""
        axes = [
            _AxisGroups.from_one_hot(obs[:, layout.one_hot_slice(axis)])
            for axis in COMPOSITIONAL_CHAIN
        ]
        links = []
        for before, groups in itertools.pairwise(axes):
            # a padding slot reads slot 0 (its output is never read back); in the other
            # direction, a padding slot of the axis before is read by no slot: the end row
            index = torch.cat([before.flat, before.flat.new_zeros(1)])[groups.gather.flatten()]
            end = torch.tensor([groups.gather.numel()], device=obs.device)
            inverse = torch.cat([groups.flat, end])[before.gather.flatten()]
            links.append(_Link(index, inverse, before.padded))
        last = axes[-1]
        return Groups(axes, links, _Link(last.flat, last.gather.flatten(), last.padded))


class GroupedBatch:
    """A batch of observations prepared for repeated calls of networks of one layout.

    `batch(net)` equals `net(obs)` for a compositional or any other network (the latter simply
    runs on the observations). `batch.regrouped(obs)` is a batch of new observations of the same
    rows' tasks (e.g. the next rollout step), which reuses the grouping.
    """

    def __init__(self, obs: torch.Tensor, groups: Groups | None = None) -> None:
        self.obs = obs
        self._groups = groups
        self._own: list[torch.Tensor] | None = None

    def __len__(self) -> int:
        return self.obs.shape[0]

    def regrouped(self, obs: torch.Tensor) -> GroupedBatch:
        """New observations whose rows have the tasks of this batch's rows, in the same order."""
        return GroupedBatch(obs, self._groups)

    def __call__(self, net: nn.Module) -> torch.Tensor:
        if not isinstance(net, CompositionalNetwork):
            return net(self.obs)
        if net.action_dim:
            raise ValueError("a grouped batch holds observations only; this network reads actions")
        if self._groups is None:
            self._groups = Groups.of(self.obs, net.layout)
        groups = self._groups
        if self._own is None:
            self._own = []
            for axis, axis_groups in zip(COMPOSITIONAL_CHAIN, groups.axes, strict=True):
                own = self.obs[:, net.layout.groups[MODULE_INPUTS[axis]]]
                self._own.append(_pad(own, axis_groups.padded)[axis_groups.gather])
        prev: torch.Tensor | None = None
        for k, (axis, axis_groups) in enumerate(zip(COMPOSITIONAL_CHAIN, groups.axes, strict=True)):
            if prev is not None:  # the previous axis' output, regrouped for this one
                prev = groups.links[k - 1](prev.flatten(0, 1)).view(*axis_groups.gather.shape, -1)
            output_act = net.output_act if axis == "robot" else None
            prev = _present_modules(
                net.stack(axis), axis_groups.modules, self._own[k], prev, output_act
            )
        assert prev is not None
        return groups.ungroup(prev.flatten(0, 1))


def _pad(rows: torch.Tensor, padded: bool) -> torch.Tensor:
    """`rows` and, where a gather holds padding slots, the zero row they read."""
    return torch.cat([rows, rows.new_zeros(1, rows.shape[1])]) if padded else rows


def _present_modules(
    stack: ModuleStack,
    modules: slice | torch.Tensor,
    own: torch.Tensor,
    prev: torch.Tensor | None,
    output_act: nn.Module | None,
) -> torch.Tensor:
    """`stack(own, prev, output_act)` with the weights of `modules` only."""

    def linear(layer: nn.Module, x: torch.Tensor) -> torch.Tensor:
        assert isinstance(layer, StackedLinear)
        weight: torch.Tensor = layer.weight[modules]
        bias: torch.Tensor = layer.bias[modules]
        return torch.baddbmm(bias.unsqueeze(1), x, weight)

    x = own
    for layer in stack.pre:
        x = stack.act(linear(layer, x))
    if prev is not None:
        x = torch.cat([prev, x], dim=-1)  # previous module's output first
    for i, layer in enumerate(stack.post):
        x = linear(layer, x)
        last = i == len(stack.post) - 1
        x = output_act(x) if (last and output_act is not None) else stack.act(x)
    return x
