"""The batched compositional network equals a plain masked-loop reference, outputs and gradients."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from compo_offline.config import compose
from compo_offline.networks import build_network
from compo_offline.networks.compositional import MODULE_INPUTS, CompositionalNetwork, Routing
from compo_offline.tasks import COMPOSITIONAL_CHAIN, all_tasks, observation_layout

LAYOUT = observation_layout(True)


def random_batch(n: int, generator: torch.Generator, tasks: list | None = None) -> torch.Tensor:
    tasks = tasks or all_tasks()
    obs = torch.randn(n, LAYOUT.dim, generator=generator, dtype=torch.float64)
    picks = torch.randint(len(tasks), (n,), generator=generator)
    obs[:, LAYOUT.task_id_slice] = torch.tensor(
        [LAYOUT.encode_task(tasks[i]) for i in picks], dtype=torch.float64
    )
    return obs


class MaskedReference(nn.Module):
    """The obvious implementation: one nn.Linear chain per module, rows selected by masks."""

    def __init__(self, fast: CompositionalNetwork) -> None:
        super().__init__()
        self.fast = fast  # only for its weights (copied) and layout
        self.layers = nn.ModuleDict()
        for axis in COMPOSITIONAL_CHAIN:
            stack = fast.stacks[axis]
            for k in range(4):
                for part in ("pre", "post"):
                    linears = nn.ModuleList()
                    for stacked in getattr(stack, part):
                        linear = nn.Linear(
                            stacked.weight.shape[1], stacked.weight.shape[2]
                        ).double()
                        with torch.no_grad():
                            linear.weight.copy_(stacked.weight[k].T)
                            linear.bias.copy_(stacked.bias[k])
                        linears.append(linear)
                    self.layers[f"{axis}_{k}_{part}"] = linears

    def forward(self, obs: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        prev = None
        for axis in COMPOSITIONAL_CHAIN:
            own = obs[:, LAYOUT.groups[MODULE_INPUTS[axis]]]
            if axis == "robot" and action is not None:
                own = torch.cat([own, action], dim=1)
            module = obs[:, LAYOUT.one_hot_slice(axis)].argmax(dim=1)
            out = None
            for k in range(4):
                mask = module == k
                x = own[mask]
                for linear in self.layers[f"{axis}_{k}_pre"]:
                    x = torch.relu(linear(x))
                if prev is not None:
                    x = torch.cat([prev[mask], x], dim=1)
                post = self.layers[f"{axis}_{k}_post"]
                for i, linear in enumerate(post):
                    x = linear(x)
                    if not (axis == "robot" and i == len(post) - 1):
                        x = torch.relu(x)
                if out is None:
                    out = own.new_zeros(len(obs), x.shape[1])
                out[mask] = x
            prev = out
        return prev


@pytest.fixture
def network_cfg():
    return compose("train", ["network=compositional"]).network


@pytest.mark.parametrize("action_dim", [0, 8])
@pytest.mark.parametrize("n_tasks", [1, 3, 256])
def test_fast_network_equals_the_masked_reference(
    network_cfg, action_dim: int, n_tasks: int
) -> None:
    generator = torch.Generator().manual_seed(n_tasks + action_dim)
    torch.manual_seed(n_tasks)
    fast = build_network(
        network_cfg, 8 if not action_dim else 1, obs_dim=93, action_dim=action_dim
    ).double()
    with torch.no_grad():  # random weights, not the small initial ones
        for p in fast.parameters():
            p.normal_(generator=generator)
            p.mul_(0.3)
    reference = MaskedReference(fast)
    tasks = all_tasks()[:: max(1, 256 // n_tasks)][:n_tasks]
    obs = random_batch(97, generator, tasks)
    action = (
        torch.randn(97, action_dim, generator=generator, dtype=torch.float64)
        if action_dim
        else None
    )
    out_fast = fast(obs, action)
    out_ref = reference(obs, action)
    torch.testing.assert_close(out_fast, out_ref, atol=1e-5, rtol=0)
    weights = torch.randn(out_fast.shape, generator=generator, dtype=torch.float64)
    grads_fast = torch.autograd.grad((out_fast * weights).sum(), list(fast.parameters()))
    grads_ref = torch.autograd.grad((out_ref * weights).sum(), list(reference.layers.parameters()))
    # reference parameters, in the same order as the stacked ones: per axis, per part, per layer, per module
    by_name = dict(reference.layers.named_parameters())
    for (name, _), grad in zip(fast.named_parameters(), grads_fast, strict=True):
        _, axis, part, index, kind = name.split(".")  # stacks.<axis>.<pre|post>.<i>.<weight|bias>
        for k in range(4):
            ref = grads_ref[list(by_name).index(f"{axis}_{k}_{part}.{index}.{kind}")]
            torch.testing.assert_close(
                grad[k].T if kind == "weight" else grad[k], ref, atol=1e-5, rtol=0
            )


def test_layer_sizes_follow_the_spec(network_cfg) -> None:
    actor = build_network(network_cfg, 8, obs_dim=93)
    shapes = {
        axis: [tuple(layer.weight.shape[1:]) for layer in [*stack.pre, *stack.post]]
        for axis, stack in actor.stacks.items()
    }
    assert shapes == {
        "obstacle": [(14, 32)],
        "object": [(14, 32), (64, 32)],
        "objective": [(17, 64), (64, 64), (96, 64)],
        "robot": [(32, 64), (64, 64), (64, 64), (128, 8)],
    }
    critic = build_network(network_cfg, 1, obs_dim=93, action_dim=8)
    assert critic.stacks["robot"].pre[0].weight.shape[1:] == (40, 64)


def test_rlkit_initialisation(network_cfg) -> None:
    torch.manual_seed(0)
    net = build_network(network_cfg, 8, obs_dim=93)
    hidden = net.stacks["objective"].pre[0]
    assert torch.all(hidden.bias == 0.1)
    assert hidden.weight.abs().max() <= 1 / 64**0.5  # fan = out_features (64), not in (17)
    assert hidden.weight.abs().max() > 1 / 64**0.5 * 0.9
    last = net.stacks["robot"].post[-1]
    assert last.weight.abs().max() <= 3e-3 and last.bias.abs().max() <= 3e-3


def test_routing_groups_rows_by_module() -> None:
    one_hot = torch.eye(4)[torch.tensor([2, 0, 2, 3, 2])]
    routing = Routing.from_one_hot(one_hot)
    assert routing.padded.tolist() == [[1, 5, 5], [5, 5, 5], [0, 2, 4], [3, 5, 5]]
    assert routing.padded[routing.module, routing.slot].tolist() == [0, 1, 2, 3, 4]


def test_compositional_needs_task_ids(network_cfg) -> None:
    with pytest.raises(ValueError, match="93-dim observation with task ids; got 77"):
        build_network(network_cfg, 8, obs_dim=77)
