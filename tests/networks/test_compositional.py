"""The batched compositional network equals a plain masked-loop reference, outputs and gradients."""

from __future__ import annotations

from contextlib import nullcontext

import pytest
import torch
from torch import nn

from compo_offline.config import compose
from compo_offline.networks import build_network, compositional
from compo_offline.networks.compositional import (
    MODULE_INPUTS,
    CompositionalNetwork,
    Routes,
    Routing,
    select_rows,
    shared_routing,
)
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


@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("action_dim", [0, 8])
@pytest.mark.parametrize("n_tasks", [1, 3, 256])
def test_fast_network_equals_the_masked_reference(
    network_cfg, action_dim: int, n_tasks: int, shared: bool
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
    with shared_routing(obs) if shared else nullcontext():
        fast(obs, action)  # inside the block a second call reuses this call's routing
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
    assert routing.padded.tolist() == [[1, 0, 0], [0, 0, 0], [0, 2, 4], [3, 0, 0]]  # pad: row 0
    assert routing.padded[routing.module, routing.slot].tolist() == [0, 1, 2, 3, 4]


def test_compositional_needs_task_ids(network_cfg) -> None:
    with pytest.raises(ValueError, match="93-dim observation with task ids; got 77"):
        build_network(network_cfg, 8, obs_dim=77)


def test_routes_of_a_batch_route_each_axis_as_its_one_hot_block() -> None:
    obs = random_batch(61, torch.Generator().manual_seed(3)).float()
    routes = Routes.of(obs, LAYOUT)
    for axis in COMPOSITIONAL_CHAIN:
        alone = Routing.from_one_hot(obs[:, LAYOUT.one_hot_slice(axis)])
        for field in ("padded", "module", "slot"):
            assert torch.equal(getattr(routes.axes[axis], field), getattr(alone, field))


def update_networks(network_cfg) -> dict[str, CompositionalNetwork]:
    """The networks of a CP-IQL update: actor, twin critics, value."""
    torch.manual_seed(0)
    return {
        "actor": build_network(network_cfg, 8, obs_dim=93),
        "q1": build_network(network_cfg, 1, obs_dim=93, action_dim=8),
        "q2": build_network(network_cfg, 1, obs_dim=93, action_dim=8),
        "value": build_network(network_cfg, 1, obs_dim=93),
    }


def update_outputs(
    nets: dict[str, CompositionalNetwork],
    obs: torch.Tensor,
    next_obs: torch.Tensor,
    action: torch.Tensor,
) -> list[torch.Tensor]:
    """Every network's output on a batch, as an update calls them, and all the gradients."""
    outputs = [
        nets["actor"](obs),
        nets["q1"](obs, action),
        nets["q2"](obs, action),
        nets["value"](obs),
        nets["value"](next_obs),
    ]
    params = [p for net in nets.values() for p in net.parameters()]
    grads = torch.autograd.grad(sum(o.square().sum() for o in outputs), params)
    return [*outputs, *grads]


@pytest.mark.parametrize("bf16", [False, True])
def test_shared_routing_is_bit_identical_to_routing_per_call(network_cfg, bf16: bool) -> None:
    generator = torch.Generator().manual_seed(1)
    nets = update_networks(network_cfg)
    obs = random_batch(300, generator).float()
    next_obs = obs + 0.1 * torch.randn(obs.shape, generator=generator)
    next_obs[:, LAYOUT.task_id_slice] = obs[:, LAYOUT.task_id_slice]  # the same tasks
    action = torch.rand(300, 8, generator=generator)
    autocast = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else nullcontext()
    with autocast:
        per_call = update_outputs(nets, obs, next_obs, action)
        with shared_routing(obs, next_obs):
            shared = update_outputs(nets, obs, next_obs, action)
    assert len(shared) == len(per_call)
    for a, b in zip(shared, per_call, strict=True):
        assert torch.equal(a, b)


def test_shared_routing_routes_each_batch_once(network_cfg, monkeypatch) -> None:
    calls = []
    real = Routes.of

    def counted(obs: torch.Tensor, layout) -> Routes:
        calls.append(obs)
        return real(obs, layout)

    monkeypatch.setattr(compositional.Routes, "of", staticmethod(counted))
    generator = torch.Generator().manual_seed(2)
    nets = update_networks(network_cfg)
    obs, other = random_batch(50, generator).float(), random_batch(50, generator).float()
    next_obs = obs.clone()
    action = torch.rand(50, 8, generator=generator)
    with shared_routing(obs, next_obs):
        update_outputs(nets, obs, next_obs, action)
        assert len(calls) == 1  # five network calls, one routing
        nets["value"](other)  # not named as sharing the batch's tasks: routed on its own
        nets["value"](other)
        assert len(calls) == 2
        other[:, LAYOUT.task_id_slice] = obs[:, LAYOUT.task_id_slice]  # changed in place
        nets["value"](other)
        assert len(calls) == 3
        with torch.autocast("cpu", dtype=torch.bfloat16):  # other padding: routed again
            nets["value"](obs)
        assert len(calls) == 4
    nets["value"](obs)  # the block is over: routing per call again
    nets["value"](obs)
    assert len(calls) == 6


def test_a_tiled_routing_is_the_routing_of_the_stacked_copies() -> None:
    routing = Routing.from_one_hot(torch.eye(4)[torch.tensor([2, 0, 2, 3, 2])])
    tiled = routing.tiled(3)
    assert tiled.padded[tiled.module, tiled.slot].tolist() == list(range(15))
    assert tiled.module.tolist() == routing.module.tolist() * 3
    assert tiled.padded.shape == (4, 3 * routing.padded.shape[1])  # padding in proportion


@pytest.mark.parametrize("name", ["mlp", "compositional"])
@pytest.mark.parametrize("shared", [False, True])
def test_a_critic_at_action_sets_equals_the_critic_on_repeated_states(
    name: str, shared: bool
) -> None:
    """forward_action_sets(obs, (M, B, A)) = forward(obs repeated M times, the M·B actions)."""
    generator = torch.Generator().manual_seed(5)
    torch.manual_seed(5)
    critic = build_network(
        compose("train", [f"network={name}"]).network, 1, obs_dim=93, action_dim=8
    ).double()
    obs = random_batch(37, generator)
    actions = torch.rand(4, 37, 8, generator=generator, dtype=torch.float64) * 2 - 1
    with shared_routing(obs) if shared else nullcontext():
        sets = critic.forward_action_sets(obs, actions)
    repeated = critic(obs.repeat(4, 1), actions.reshape(-1, 8)).view(4, 37, 1)
    torch.testing.assert_close(sets, repeated, atol=1e-10, rtol=0)
    weights = torch.randn(sets.shape, generator=generator, dtype=torch.float64)
    grads = torch.autograd.grad((sets * weights).sum(), list(critic.parameters()))
    expected = torch.autograd.grad((repeated * weights).sum(), list(critic.parameters()))
    for grad, want in zip(grads, expected, strict=True):
        torch.testing.assert_close(grad, want, atol=1e-10, rtol=0)


@pytest.mark.parametrize("grad", [True, False])
def test_select_rows_gathers_and_routes_the_gradient_back(grad: bool) -> None:
    """Rows 2, 0 and a padding read of row 0 from 3 rows: the gather, and (with a gradient) each
    input row's gradient from the one output row that reads it (row 1 is read by none)."""
    rows = torch.arange(6.0).view(3, 2).requires_grad_(grad)
    index = torch.tensor([2, 0, 0])
    inverse = torch.tensor([1, 3, 0])  # output row reading input row j; 3 = none
    out = select_rows(rows, index, inverse, True)
    assert torch.equal(out, torch.tensor([[4.0, 5.0], [0.0, 1.0], [0.0, 1.0]]))
    assert out.requires_grad is grad
    if grad:
        out.backward(torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]))
        assert rows.grad is not None
        assert torch.equal(rows.grad, torch.tensor([[3.0, 4.0], [0.0, 0.0], [1.0, 2.0]]))
