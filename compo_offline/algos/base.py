"""The contract of an offline algorithm, its registry, and the update steps they share.

An algorithm is one module of this package: its config dataclass at the top (the Hydra schema
that `conf/algo/<name>.yaml` extends), its loss in the module docstring, loss functions, and an
agent class registered with `@register("<name>", config=..., label=...)`. The registry is what
the config schema, the CLI, the report labels and the tests read (`compo_offline.algos`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import torch
from torch import nn


@dataclass
class TensorBatch:
    """A minibatch of transitions as float tensors on the training device."""

    observations: torch.Tensor  # (B, obs_dim)
    actions: torch.Tensor  # (B, action_dim)
    rewards: torch.Tensor  # (B, 1)
    next_observations: torch.Tensor  # (B, obs_dim)
    terminals: torch.Tensor  # (B, 1), 1.0 where the episode ended in a terminal state


class OfflineAgent(Protocol):
    """What `compo train`, `compo eval` and the checkpoints use of an algorithm."""

    def __init__(
        self, cfg: Any, network_cfg: Any, obs_dim: int, action_dim: int, device: torch.device
    ) -> None: ...

    @property
    def actor(self) -> nn.Module:
        """The network `act` uses: the only part policy.pt saves."""
        ...

    def update(self, batch: TensorBatch) -> dict[str, float]:
        """One gradient step (all of the algorithm's networks); named losses as floats."""
        ...

    def act(self, observations: torch.Tensor) -> torch.Tensor:
        """Deterministic actions in [-1, 1] for (B, obs_dim) observations, without gradients."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything a bit-exact resume needs: networks, targets, optimisers, counters."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` saved."""
        ...


@dataclass(frozen=True)
class AlgorithmSpec:
    """One registered algorithm."""

    name: str  # `algo.kind`, the conf/algo YAML and the run-directory label
    label: str  # the name in reports; its compositional version is "CP-" + label
    config: type  # the config dataclass: the schema of the `algo` node
    agent: type[OfflineAgent]


REGISTRY: dict[str, AlgorithmSpec] = {}
Agent = TypeVar("Agent")


def register(name: str, *, config: type, label: str) -> Callable[[Agent], Agent]:
    """Class decorator: add the agent class to the registry under `name`.

    The config dataclass must have a `kind` field defaulting to `name` (the discriminator the
    config schema picks it by) and a `steps` field (the default of `train.steps`).
    """

    def decorate(agent: Agent) -> Agent:
        fields = {f.name: f for f in dataclasses.fields(config)}
        if "kind" not in fields or fields["kind"].default != name or "steps" not in fields:
            raise TypeError(f"{config.__name__} needs kind: str = {name!r} and a steps field")
        if name in REGISTRY and REGISTRY[name].agent is not agent:
            raise ValueError(f"algorithm {name!r} is registered twice")
        REGISTRY[name] = AlgorithmSpec(name, label, config, agent)  # type: ignore[arg-type]
        return agent

    return decorate


class AgentBase:
    """`actor`, `act`, `state_dict` and `load_state_dict` from two class attributes.

    `policy` is the head whose `forward` is the deterministic action; `checkpointed` names the
    attributes a checkpoint holds (modules, optimisers, and plain int or float values).
    """

    policy: nn.Module
    checkpointed: tuple[str, ...]

    @property
    def actor(self) -> nn.Module:
        """The network `act` uses (saved in policy.pt)."""
        return self.policy

    @torch.no_grad()
    def act(self, observations: torch.Tensor) -> torch.Tensor:
        """Deterministic actions: the policy head's forward."""
        return self.policy(observations)

    def state_dict(self) -> dict[str, Any]:
        """The `checkpointed` attributes' states, for checkpoints."""
        return {name: _state_of(getattr(self, name)) for name in self.checkpointed}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` saved."""
        for name in self.checkpointed:
            current = getattr(self, name)
            if isinstance(current, int | float):
                setattr(self, name, type(current)(state[name]))
            else:
                current.load_state_dict(state[name])


def _state_of(value: Any) -> Any:
    return value if isinstance(value, int | float) else value.state_dict()


# --- update helpers ------------------------------------------------------------------------------


def adam(params: Iterable[torch.nn.Parameter], lr: float, cfg: Any) -> torch.optim.Adam:
    """Adam with the betas and eps of the algorithm config (d3rlpy's defaults: 0.9/0.999, 1e-8)."""
    return torch.optim.Adam(params, lr=lr, betas=tuple(cfg.adam_betas), eps=cfg.adam_eps)


def gradient_step(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    """zero_grad, backward, step."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """θ̄ ← (1 − τ)·θ̄ + τ·θ for every parameter."""
    for target_param, param in zip(target.parameters(), online.parameters(), strict=True):
        target_param.lerp_(param, tau)


def twin_critic_loss(q_values: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Σ_i mean((Q_i − y)²) for stacked (n, B, 1) critic values and a (B, 1) target."""
    return sum(((q - target) ** 2).mean() for q in q_values.unbind())  # type: ignore[return-value]


@contextmanager
def frozen(module: nn.Module) -> Iterator[None]:
    """No parameter gradients for `module` inside (an actor loss through the critics)."""
    module.requires_grad_(False)
    try:
        yield
    finally:
        module.requires_grad_(True)
