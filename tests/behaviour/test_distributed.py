"""Distributed PPO: the launch environment, and two gloo ranks against one process."""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Any

import pytest
import torch
import torch.multiprocessing as tmp

from compo_offline.behaviour.distributed import (
    DistributedError,
    Launch,
    first_host,
    launch_from_env,
    ranks_of_launch,
)
from compo_offline.behaviour.ppo import MultiTaskPPO, PPOBuffer, train_epochs
from compo_offline.config import compose
from compo_offline.envs.vector import VectorEnv
from compo_offline.tasks import ACTION_DIM, OBS_DIM, all_tasks, observation_layout
from tests.behaviour.test_ppo import ToyEnv, toy_agent

TASKS = 3  # rank 0 steps tasks 0 and 2, rank 1 task 1


def test_torchrun_and_srun_environments_name_the_world() -> None:
    torchrun = {"WORLD_SIZE": "4", "RANK": "2", "LOCAL_RANK": "0", "MASTER_ADDR": "h1",
                "MASTER_PORT": "29500"}  # fmt: skip
    assert launch_from_env(torchrun) == Launch(2, 4, 0, "h1", 29500)
    srun = {"SLURM_STEP_NUM_TASKS": "8", "SLURM_PROCID": "5", "SLURM_LOCALID": "1",
            "SLURM_STEP_NODELIST": "gpu[07-08]", "SLURM_JOB_ID": "1234"}  # fmt: skip
    assert launch_from_env(srun) == Launch(5, 8, 1, "gpu07", 21_234)
    assert launch_from_env({**srun, "MASTER_ADDR": "login", "MASTER_PORT": "1"}).master_addr == (
        "login"
    )
    # a batch script outside srun, a world of one, nothing at all: one process
    assert launch_from_env({"SLURM_NTASKS": "8", "SLURM_PROCID": "0"}) is None
    assert launch_from_env({"WORLD_SIZE": "1"}) is None
    assert launch_from_env({}) is None
    with pytest.raises(DistributedError, match="needs RANK, MASTER_ADDR and MASTER_PORT"):
        launch_from_env({"WORLD_SIZE": "2", "RANK": "0"})
    with pytest.raises(DistributedError, match="rank 3 of a world of 2"):
        launch_from_env({**torchrun, "WORLD_SIZE": "2", "RANK": "3"})
    with pytest.raises(DistributedError, match="RANK='x' is not an integer"):
        launch_from_env({**torchrun, "RANK": "x"})


def test_first_host_of_a_slurm_node_list() -> None:
    assert first_host("node[03-05,9],gpu1") == "node03"
    assert first_host("a1,b2") == "a1"
    assert first_host("solo") == "solo"
    assert first_host("n[7,2]") == "n7"


def compositional_buffer(task_ids: list[int], rows: int = 6) -> PPOBuffer:
    """Rows of the run-wide tasks `task_ids` (each seeded by its id), task-major."""
    layout, tasks = observation_layout(True), all_tasks()
    parts = []
    for task_id in task_ids:
        g = torch.Generator().manual_seed(task_id)
        obs = torch.randn(rows, OBS_DIM, generator=g)
        obs[:, layout.task_id_slice] = torch.tensor(layout.encode_task(tasks[17 * task_id]))
        noise = [torch.randn(rows, generator=g) for _ in range(3)]
        parts.append((obs, torch.randn(rows, ACTION_DIM, generator=g), -8 + noise[0], *noise[1:]))
    columns = [torch.cat(c) for c in zip(*parts, strict=True)]
    task = torch.arange(len(task_ids)).repeat_interleave(rows)
    return PPOBuffer(*columns, task=task, num_tasks=len(task_ids))


def compositional_agent() -> MultiTaskPPO:
    cfg = compose("collect", ["behaviour.train_pi_iters=4", "behaviour.train_v_iters=4"])
    return MultiTaskPPO(cfg.behaviour, cfg.behaviour.network, OBS_DIM, ACTION_DIM, seed=0)


def parameters(agent: MultiTaskPPO) -> list[torch.Tensor]:
    return [p.detach().clone() for p in [*agent.actor.parameters(), *agent.critic.parameters()]]


def one_epoch_each(ranks: Any, task_ids: list[int]) -> dict[str, Any]:
    """One toy-env epoch of PPO on `task_ids` and one compositional update on their rows."""
    toy = toy_agent(seed=4)
    with VectorEnv([all_tasks()[i].name for i in task_ids], num_workers=1, env_fn=ToyEnv) as pool:
        epoch = next(train_epochs(pool, toy, 12, task_ids=task_ids, seed=9, ranks=ranks))
    agent = compositional_agent()
    stats = agent.update(compositional_buffer(task_ids), ranks)
    return {"toy": (parameters(toy), epoch.losses), "compositional": (parameters(agent), stats)}


def _rank_main(rank: int, port: int, out: str) -> None:
    os.environ.update({"WORLD_SIZE": "2", "RANK": str(rank), "MASTER_ADDR": "127.0.0.1",
                       "MASTER_PORT": str(port)})  # fmt: skip
    torch.set_num_threads(1)
    with ranks_of_launch(torch.device("cpu")) as ranks:
        result = one_epoch_each(ranks, ranks.share(list(range(TASKS))))
        agent = compositional_agent()
        ranks.check_same({"actor": agent.actor}, "at the start")
        if rank == 1:
            with torch.no_grad():
                next(agent.actor.parameters()).add_(1e-7)
        try:
            ranks.check_same({"actor": agent.actor}, "after the nudge")
        except DistributedError as err:
            result["refused"] = str(err)
    torch.save(result, Path(out) / f"rank{rank}.pt")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
def test_two_gloo_ranks_match_one_process_after_one_epoch(tmp_path: Path) -> None:
    tmp.start_processes(
        _rank_main, args=(free_port(), str(tmp_path)), nprocs=2, start_method="spawn"
    )
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in range(2)]
    alone = one_epoch_each(None, list(range(TASKS)))
    for key in ("toy", "compositional"):
        params, stats = alone[key]
        for rank in ranks:
            for got, want in zip(rank[key][0], params, strict=True):
                torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
            assert rank[key][1] == pytest.approx(stats, rel=1e-5, abs=1e-5)  # float32 losses
    for rank in ranks:  # every rank refuses to go on with the nudged parameters
        assert rank["refused"] == "the parameters of rank(s) 1 differ from rank 0 after the nudge"
