"""One harness for every algorithm (STYLE.md): finite losses, moving parameters, exact reloads."""

from __future__ import annotations

import copy
from typing import Any

import torch

from compo_offline.algos import TensorBatch, build_algorithm
from compo_offline.config import compose
from compo_offline.tasks import ACTION_DIM, OBS_DIM, all_tasks, observation_layout


def synthetic_batch(n: int, seed: int) -> TensorBatch:
    """Random CompoSuite-shaped transitions with valid one-hot task ids."""
    generator = torch.Generator().manual_seed(seed)
    layout = observation_layout(True)
    tasks = all_tasks()

    def observations() -> torch.Tensor:
        obs = torch.randn(n, OBS_DIM, generator=generator)
        picks = torch.randint(len(tasks), (n,), generator=generator)
        obs[:, layout.task_id_slice] = torch.tensor([layout.encode_task(tasks[i]) for i in picks])
        return obs

    obs = observations()
    next_obs = obs.clone()
    next_obs[:, : layout.task_id_slice.start] += 0.01 * torch.randn(
        n, layout.task_id_slice.start, generator=generator
    )
    return TensorBatch(
        observations=obs,
        actions=torch.rand(n, ACTION_DIM, generator=generator) * 2 - 1,
        rewards=torch.rand(n, 1, generator=generator),
        next_observations=next_obs,
        terminals=(torch.rand(n, 1, generator=generator) < 0.05).float(),
    )


def make_algorithm(algo: str, seed: int = 0) -> Any:
    cfg = compose("train", [f"algo={algo}"])
    torch.manual_seed(seed)
    return build_algorithm(cfg, OBS_DIM, ACTION_DIM, torch.device("cpu"))


def check_algorithm(algo: str) -> None:
    """The checks every algorithm must pass."""
    batch = synthetic_batch(64, seed=1)
    agent = make_algorithm(algo)
    before = [p.detach().clone() for p in _parameters(agent)]
    losses = [agent.update(batch) for _ in range(3)]
    assert all(torch.isfinite(torch.tensor(list(step.values()))).all() for step in losses)
    moved = [
        not torch.equal(a, b.detach()) for a, b in zip(before, _parameters(agent), strict=True)
    ]
    assert sum(moved) >= len(moved) * 0.9, "most parameters should move"

    # save -> load into a fresh agent gives identical actions and identical next updates
    clone = make_algorithm(algo, seed=123)
    clone.load_state_dict(copy.deepcopy(agent.state_dict()))
    torch.testing.assert_close(
        clone.act(batch.observations), agent.act(batch.observations), rtol=0, atol=0
    )
    assert clone.update(batch) == agent.update(batch)

    # same seed -> same losses
    first = make_algorithm(algo, seed=7)
    second = make_algorithm(algo, seed=7)
    assert [first.update(batch) for _ in range(2)] == [second.update(batch) for _ in range(2)]
    actions = agent.act(batch.observations)
    assert actions.shape == (64, ACTION_DIM) and actions.abs().max() <= 1


def _parameters(agent: Any) -> list[torch.Tensor]:
    params: list[torch.Tensor] = []
    for value in vars(agent).values():
        if isinstance(value, torch.nn.Module):
            params += [p for p in value.parameters() if p.requires_grad]
    return params
