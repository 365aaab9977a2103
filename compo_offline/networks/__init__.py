"""Networks shared by every algorithm and behaviour agent: `build_network(cfg, ...)`."""

from __future__ import annotations

from typing import Any

from torch import nn

from compo_offline.networks.compositional import CompositionalNetwork, ModuleSpec
from compo_offline.networks.mlp import MLP
from compo_offline.tasks import COMPOSITIONAL_CHAIN, observation_layout


def build_network(
    cfg: Any,
    out_dim: int,
    *,
    obs_dim: int,
    action_dim: int = 0,
    output_activation: str = "identity",
) -> nn.Module:
    """The network the `network` config names (mlp or compositional) with `out_dim` outputs.

    `action_dim` > 0 makes a critic that also reads an action. The compositional network needs
    the 93-dim observation with task ids.
    """
    if cfg.name == "mlp":
        return MLP(
            obs_dim,
            out_dim,
            list(cfg.hidden_sizes),
            action_dim=action_dim,
            activation=cfg.activation,
            output_activation=output_activation,
        )
    if cfg.name == "compositional":
        layout = observation_layout(True)
        if obs_dim != layout.dim:
            raise ValueError(
                f"the compositional network reads the {layout.dim}-dim observation with task ids; "
                f"got {obs_dim} dims"
            )
        modules = {
            axis: ModuleSpec(list(cfg.modules[axis].hidden), cfg.modules[axis].interface_depth)
            for axis in COMPOSITIONAL_CHAIN
        }
        return CompositionalNetwork(
            out_dim,
            modules,
            action_dim=action_dim,
            activation=cfg.activation,
            output_activation=output_activation,
            init=cfg.init,
        )
    raise ValueError(f"network.name={cfg.name!r}; valid: mlp, compositional")
