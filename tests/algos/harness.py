"""One harness for every registered algorithm (STYLE.md), its compositional version included.

`check_algorithm(name)`: finite losses with the same keys every update, moving parameters,
actions in [-1, 1], same seed → same losses, save → load reproduces actions, a resume from a
checkpoint (through torch.save with weights_only, as `compo train`'s) continues bit for bit,
and a diverging update reports a non-finite loss, which is what stops `compo train`.
`check_learns(name)`: the deterministic action moves toward the best action of a tiny task.
"""

from __future__ import annotations

import copy
import io
import math
from typing import Any

import torch

from compo_offline.algos import TensorBatch, algorithms, build_algorithm
from compo_offline.config import compose
from compo_offline.tasks import ACTION_DIM, OBS_DIM, all_tasks, observation_layout


def registered_names() -> list[str]:
    """Every algorithm and its compositional version: bc, cp_bc, iql, cp_iql, ..."""
    return [label for name in algorithms() for label in (name, f"cp_{name}")]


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


def make_algorithm(algo: str, seed: int = 0, overrides: tuple[str, ...] = ()) -> Any:
    cfg = compose("train", [f"algo={algo}", *overrides])
    torch.manual_seed(seed)
    return build_algorithm(cfg, OBS_DIM, ACTION_DIM, torch.device("cpu"))


def seeded_updates(agent: Any, batch: TensorBatch, count: int, seed: int) -> list[dict]:
    """`count` updates from torch's RNG at `seed` (algorithms draw their noise from it)."""
    torch.manual_seed(seed)
    return [agent.update(batch) for _ in range(count)]


def check_algorithm(algo: str) -> None:
    """The checks every algorithm must pass."""
    batch = synthetic_batch(64, seed=1)
    agent = make_algorithm(algo)
    before = [p.detach().clone() for p in _parameters(agent)]
    losses = seeded_updates(agent, batch, 3, seed=0)
    assert all(step.keys() == losses[0].keys() for step in losses), "the same keys every update"
    assert all(math.isfinite(v) for step in losses for v in step.values()), losses
    moved = [
        not torch.equal(a, b.detach()) for a, b in zip(before, _parameters(agent), strict=True)
    ]
    assert sum(moved) >= len(moved) * 0.9, "most parameters should move"
    actions = agent.act(batch.observations)
    assert actions.shape == (64, ACTION_DIM) and actions.abs().max() <= 1

    # a checkpoint (as compo train writes it) into a fresh agent: same actions, same updates
    state = _round_trip({"agent": agent.state_dict(), "rng": torch.get_rng_state()})
    clone = make_algorithm(algo, seed=123)
    clone.load_state_dict(state["agent"])
    torch.testing.assert_close(
        clone.act(batch.observations), agent.act(batch.observations), rtol=0, atol=0
    )
    torch.set_rng_state(state["rng"])
    resumed = [clone.update(batch) for _ in range(3)]
    torch.set_rng_state(state["rng"])
    assert resumed == [agent.update(batch) for _ in range(3)]
    for a, b in zip(_parameters(agent), _parameters(clone), strict=True):
        assert torch.equal(a, b)

    # same seed -> same losses
    first, second = make_algorithm(algo, seed=7), make_algorithm(algo, seed=7)
    assert seeded_updates(first, batch, 2, 5) == seeded_updates(second, batch, 2, 5)

    # divergence shows in the losses `compo train` checks
    poisoned = copy.copy(batch)
    poisoned.observations = torch.full_like(batch.observations, math.nan)
    assert not all(math.isfinite(v) for v in agent.update(poisoned).values())


def bandit_batch(n: int, seed: int) -> tuple[TensorBatch, torch.Tensor]:
    """A one-step task: reward 1 − mean((a − a*(s))²), data actions a* + noise; also a*(s)."""
    batch = synthetic_batch(n, seed)
    weights = torch.randn(OBS_DIM, ACTION_DIM, generator=torch.Generator().manual_seed(0)) * 0.1
    best = torch.tanh(batch.observations @ weights)
    noise = torch.randn(n, ACTION_DIM, generator=torch.Generator().manual_seed(seed + 1))
    batch.actions = (best + 0.2 * noise).clamp(-1, 1)
    batch.rewards = 1 - ((batch.actions - best) ** 2).mean(dim=1, keepdim=True)
    batch.terminals = torch.ones(n, 1)
    return batch, best


def check_learns(algo: str, steps: int, overrides: tuple[str, ...] = ()) -> tuple[float, float]:
    """Distance of the deterministic action to a*(s) on held-out states, before and after."""
    agent = make_algorithm(algo, overrides=overrides)
    held_out, best = bandit_batch(256, seed=50)

    def distance() -> float:
        return float(((agent.act(held_out.observations) - best) ** 2).mean())

    start = distance()
    batches = [bandit_batch(256, seed)[0] for seed in range(8)]
    torch.manual_seed(0)
    for step in range(steps):
        agent.update(batches[step % 8])
    return start, distance()


def _round_trip(state: dict[str, Any]) -> dict[str, Any]:
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


def _parameters(agent: Any) -> list[torch.Tensor]:
    params: list[torch.Tensor] = []
    for value in vars(agent).values():
        if isinstance(value, torch.nn.Module):
            params += [p for p in value.parameters() if p.requires_grad]
    return params
