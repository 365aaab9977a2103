"""The grouped batch: one routing per batch, only the modules present, the network's outputs."""

from __future__ import annotations

import pytest
import torch

from compo_offline.behaviour.grouped import GroupedBatch
from compo_offline.config import compose
from compo_offline.networks import build_network
from compo_offline.tasks import OBS_DIM, all_tasks, observation_layout


def observations(task_indices: list[int], rows_per_task: int, seed: int = 0) -> torch.Tensor:
    layout, tasks = observation_layout(True), all_tasks()
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(len(task_indices) * rows_per_task, OBS_DIM, generator=g)
    ids = torch.tensor([layout.encode_task(tasks[i]) for i in task_indices], dtype=obs.dtype)
    obs[:, layout.task_id_slice] = ids.repeat_interleave(rows_per_task, 0)
    return obs[torch.randperm(len(obs), generator=g)]  # tasks interleaved


@pytest.mark.parametrize(
    "task_indices",
    [[0], [0, 1, 2, 3], [5, 77, 130, 201, 255], list(range(0, 256, 9))],
    ids=["one task", "one robot object obstacle", "mixed", "every axis full"],
)
@pytest.mark.parametrize("out_dim", [8, 1])
def test_grouped_forward_and_gradients_equal_the_network(
    task_indices: list[int], out_dim: int
) -> None:
    net_cfg = compose("collect", ["network=compositional"]).network
    torch.manual_seed(0)
    net = build_network(net_cfg, out_dim, obs_dim=OBS_DIM, output_activation="tanh")
    obs = observations(task_indices, 7)
    batch = GroupedBatch(obs)
    expected = net(obs)
    for _ in range(2):  # the cached grouping serves every call
        torch.testing.assert_close(batch(net), expected, rtol=1e-6, atol=1e-6)
    weights = torch.randn(expected.shape, generator=torch.Generator().manual_seed(1))
    (expected * weights).sum().backward()
    reference = [p.grad.clone() for p in net.parameters()]
    net.zero_grad()
    (batch(net) * weights).sum().backward()
    for p, ref in zip(net.parameters(), reference, strict=True):
        torch.testing.assert_close(p.grad, ref, rtol=1e-5, atol=1e-6)


def test_other_networks_run_on_the_observations() -> None:
    mlp = torch.nn.Linear(OBS_DIM, 3)
    obs = observations([0, 1], 2)
    torch.testing.assert_close(GroupedBatch(obs)(mlp), mlp(obs))


def test_a_regrouped_batch_reuses_the_grouping_for_new_observations() -> None:
    net_cfg = compose("collect", ["network=compositional"]).network
    net = build_network(net_cfg, 8, obs_dim=OBS_DIM)
    first = observations([3, 40, 41], 2, seed=0)
    later = first.clone()
    later[:, :14] = torch.randn(6, 14)  # the object moved; the tasks are the same
    batch = GroupedBatch(first)
    batch(net)
    torch.testing.assert_close(batch.regrouped(later)(net), net(later), rtol=1e-6, atol=1e-6)
