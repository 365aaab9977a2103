"""Full training steps per second of BC, IQL, CP-BC and CP-IQL, beside d3rlpy 2.8.1 BC and IQL.

What: a step is what `compo train` does per update: `Sampler.sample()` from an in-memory
`Replay`, `TensorSampler`, `train.update_step`. Each algorithm is timed with one torch thread at
batch 1024, 8192 and 57344 (= 224 tasks × 256), in float32 and under
`torch.autocast("cpu", dtype=torch.bfloat16)`. Measured in the same run, beside it:

- anchor, d3rlpy 2.8.1 (`--d3rlpy-python`, an interpreter with d3rlpy; "skipped" without it):
  this script re-runs itself there as a worker, rebuilds the same synthetic data from the same
  seed (the checksums are compared) and times d3rlpy's full step as its `fit` loop runs it,
  `MDPDataset.sample_transition_batch` + `update`: BC (deterministic policy, lr 1e-3) and IQL
  (lr 3e-4, expectile 0.7, weight_temp 3, max_weight 100), MLP 256-256 encoders. Each d3rlpy
  case is timed right after ours of the same row (the worker waits idle meanwhile), so both
  see the same background load.
- CP-BC and CP-IQL: the masked-loop reference, the same agent with every compositional network
  replaced by the plain implementation (per axis a Python loop over the four modules, rows
  picked by boolean masks, one `nn.Linear` chain per module, the fast network's initial weights
  copied), checked to give the fast network's losses on a first step.
- the matmul floor: the update's dense matmuls (every forward pass, and every backward pass:
  weight gradient, and input gradient where the layer's input needs one; compositional layers
  per module with the batch's true row counts, no padding) as bare `torch.mm` calls on
  preallocated contiguous operands (one set per shape, so they stay warm in cache: a lower
  bound). Floor fraction = floor time / step time (1 = a step that only does its matmuls). The
  bf16 floor is the same sequence in bfloat16, against the bf16 step.

Every figure is the median over the timed steps, after warm-up steps. Data: `--tasks` tasks
(default 32; every element of every axis equally often, so batches mix modules evenly;
`--random-tasks` for a seeded random draw instead) ×
`--rows-per-task` rows: 93-dim float32 observations with the tasks' one-hot ids, 8-dim actions
in [-1, 1], rewards in [0, 1], 500-step episodes, a fifth of them ending early on a terminal.

Targets (fp32, 1 thread, full step) at batch ≥ 8192: BC ≥ 2×, IQL ≥ 2× (issue 16), and TD3+BC,
CQL, AWAC ≥ 1.5× (issue 14) d3rlpy 2.8.1; CP-BC ≥ 15 and CP-IQL ≥ 2.8 steps/s at 8192 (2× the
paper's d3rlpy-1.1.1 code, 7.5 and 1.4). Quoted anchors on this machine class: d3rlpy 2.8.1 BC 69
/ 4.8 / 0.65 at 1024 / 8192 / 57344, IQL 16.8 / 2.0; the paper's code CP-BC 40.5 / 7.5, CP-IQL 6.1
/ 1.4 at 1024 / 8192.

Usage: .venv/bin/python scripts/bench_train.py [--quick] [--batches 1024 8192 57344]
           [--algos bc iql cp_bc cp_iql] [--d3rlpy-python /tmp/d3venv/bin/python]
           [--seconds 5] [--tasks 32] [--rows-per-task 25000] [--random-tasks] [--json FILE]
           [--device cuda] [--no-bf16 | --force-bf16]
bf16 is timed only where the device runs bf16 matmuls natively (a 256³ probe, at least a quarter
of fp32's rate); on CPUs that emulate it the bf16 columns read "—" and the header says why.
The results table goes to stdout, progress to stderr. Only numpy and torch are imported at the
top: the d3rlpy side runs in an interpreter without this project.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from datetime import date
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from torch import nn

ALGOS = (
    "bc", "iql", "td3bc", "cql", "awac", "cp_bc", "cp_iql", "cp_td3bc", "cp_cql", "cp_awac"
)  # fmt: skip
FLOOR_ALGOS = ("bc", "iql", "awac", "cp_bc", "cp_iql")  # the matmul floor is modelled for these
BATCHES = (1024, 8192, 57344)
DEFAULT_D3RLPY = "/tmp/d3venv/bin/python"
OBS_DIM, ACTION_DIM, ID_DIM, HORIZON = 93, 8, 16, 500
RESULT_MARK = "BENCH_TRAIN_RESULT "
# Quoted anchors (steps/s on this machine class, not measured here) and the targets.
PAPER_CP = {"cp_bc": {1024: 40.5, 8192: 7.5}, "cp_iql": {1024: 6.1, 8192: 1.4}}
TARGET_VS_D3RLPY = {"bc": 2.0, "iql": 2.0, "td3bc": 1.5, "cql": 1.5, "awac": 1.5}  # × d3rlpy
# 2.8.1 at batch >= 8192
TARGET_CP = {"cp_bc": 15.0, "cp_iql": 2.8}  # steps/s at batch 8192


# --- shared by both interpreters: data and timing -------------------------------------------------


def synthetic_arrays(
    seed: int, task_ids: np.ndarray, id_start: int, rows_per_task: int
) -> dict[str, np.ndarray]:
    """CompoSuite-shaped rows of len(task_ids) tasks, task after task; numpy only, seeded.

    Episodes are 500 steps; with probability 0.2 one ends early on a terminal. The last episode
    of a task is truncated at `rows_per_task` (ends on a timeout, or a terminal if very short).
    """
    rng = np.random.default_rng(seed)
    tasks = len(task_ids)
    rows = tasks * rows_per_task
    observations = rng.standard_normal((rows, OBS_DIM), dtype=np.float32)
    observations[:, id_start : id_start + ID_DIM] = np.repeat(task_ids, rows_per_task, axis=0)
    actions = rng.uniform(-1.0, 1.0, (rows, ACTION_DIM)).astype(np.float32)
    rewards = rng.uniform(0.0, 1.0, rows).astype(np.float32)
    terminals = np.zeros(rows, dtype=bool)
    timeouts = np.zeros(rows, dtype=bool)
    for t in range(tasks):
        pos, stop = t * rows_per_task, (t + 1) * rows_per_task
        while pos < stop:
            remaining = stop - pos
            if remaining <= HORIZON:
                length, terminal = remaining, remaining < 10
            else:
                terminal = bool(rng.random() < 0.2)
                length = int(rng.integers(100, HORIZON + 1)) if terminal else HORIZON
            pos += length
            (terminals if terminal else timeouts)[pos - 1] = True
    return {
        "observations": observations,
        "actions": actions,
        "rewards": rewards,
        "terminals": terminals,
        "timeouts": timeouts,
    }


def checksum(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over the arrays' bytes, to check that both interpreters built the same data."""
    digest = hashlib.sha256()
    for key in sorted(arrays):
        digest.update(key.encode())
        digest.update(np.ascontiguousarray(arrays[key]).tobytes())
    return digest.hexdigest()[:16]


@dataclass(frozen=True)
class Timing:
    """Warm-up steps, then at least `min_steps` timed steps and `seconds` (at most `max_steps`)."""

    warmup: int
    min_steps: int
    seconds: float
    max_steps: int = 1000


def timing_for(batch: int, quick: bool, seconds: float) -> Timing:
    """Warm-up and timed steps: a few at 57344 (slow steps), one each with --quick."""
    if quick:
        return Timing(warmup=1, min_steps=1, seconds=0.0)
    return Timing(warmup=2, min_steps=5, seconds=seconds) if batch <= 8192 else Timing(1, 3, 0.0)


def measure(step: Callable[[], object], timing: Timing) -> dict[str, float]:
    """Median seconds per step over at least `min_steps` and `seconds`, after warm-up."""
    for _ in range(timing.warmup):
        step()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < timing.min_steps or (
        time.perf_counter() - start < timing.seconds and len(times) < timing.max_steps
    ):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    return {
        "steps_per_s": 1.0 / median,
        "median_s": median,
        "steps": len(times),
        "fastest_per_s": 1.0 / min(times),
        "slowest_per_s": 1.0 / max(times),
    }


# --- the d3rlpy side (runs in --d3rlpy-python) ----------------------------------------------------


def d3rlpy_child(spec: dict[str, Any]) -> None:
    """Serve d3rlpy 2.8.1 timings: build the spec's data, then time one case per stdin line.

    Answers are `RESULT_MARK` + JSON lines on stdout (d3rlpy may log there too): first the
    versions and the data's checksum, then for each `{"algo": ..., "batch": ...}` request the
    `measure` of d3rlpy's full step. Idle (blocked on stdin) while the parent times its own.
    """
    import d3rlpy
    from d3rlpy.models.encoders import VectorEncoderFactory

    torch.set_num_threads(1)
    d3rlpy.seed(spec["seed"])
    arrays = synthetic_arrays(
        spec["seed"], np.asarray(spec["task_ids"], np.float32), spec["id_start"], spec["rows"]
    )
    digest = checksum(arrays)
    dataset = d3rlpy.dataset.MDPDataset(
        observations=arrays["observations"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminals=arrays["terminals"].astype(np.float32),
        timeouts=arrays["timeouts"].astype(np.float32),
    )
    del arrays
    hello = {"version": d3rlpy.__version__, "torch": torch.__version__, "numpy": np.__version__}
    print(RESULT_MARK + json.dumps({**hello, "checksum": digest}), flush=True)

    def config(algo: str, batch: int) -> Any:
        mlp = VectorEncoderFactory(hidden_units=[256, 256])
        if algo == "bc":
            return d3rlpy.algos.BCConfig(
                batch_size=batch,
                learning_rate=1e-3,
                policy_type="deterministic",
                encoder_factory=mlp,
            )
        if algo == "td3bc":  # d3rlpy's defaults: alpha 2.5, noise 0.2 / 0.5, delay 2
            return d3rlpy.algos.TD3PlusBCConfig(
                batch_size=batch, actor_encoder_factory=mlp, critic_encoder_factory=mlp
            )
        if algo == "cql":  # the Lagrangian alpha off, as ours by default
            return d3rlpy.algos.CQLConfig(
                batch_size=batch,
                actor_encoder_factory=mlp,
                critic_encoder_factory=mlp,
                alpha_learning_rate=0.0,
            )
        if algo == "awac":
            return d3rlpy.algos.AWACConfig(
                batch_size=batch, actor_encoder_factory=mlp, critic_encoder_factory=mlp
            )
        return d3rlpy.algos.IQLConfig(
            batch_size=batch,
            actor_learning_rate=3e-4,
            critic_learning_rate=3e-4,
            actor_encoder_factory=mlp,
            critic_encoder_factory=mlp,
            value_encoder_factory=mlp,
            gamma=0.99,
            tau=0.005,
            n_critics=2,
            expectile=0.7,
            weight_temp=3.0,
            max_weight=100.0,
        )

    for line in sys.stdin:
        request = json.loads(line)
        algo, batch = request["algo"], request["batch"]
        agent = config(algo, batch).create(device=False)
        agent.build_with_dataset(dataset)

        def step(agent: Any = agent, batch: int = batch) -> None:
            agent.update(dataset.sample_transition_batch(batch))

        result = measure(step, timing_for(batch, spec["quick"], spec["seconds"]))
        print(RESULT_MARK + json.dumps(result), flush=True)
        del agent


class D3rlpyWorker:
    """The d3rlpy child process, asked for one case at a time; `info` is its hello line."""

    def __init__(self, python: str, spec: dict[str, Any]) -> None:
        env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
        args = [python, str(Path(__file__).resolve()), "--d3rlpy-child", json.dumps(spec)]
        self.process = subprocess.Popen(
            args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
        )
        self.info: dict[str, Any] = {}

    def _answer(self) -> dict[str, Any]:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            if line.startswith(RESULT_MARK):
                answer: dict[str, Any] = json.loads(line[len(RESULT_MARK) :])
                return answer
        raise SystemExit(f"the d3rlpy child stopped (exit {self.process.wait()})")

    def ready(self) -> dict[str, Any]:
        """Wait until the child has built its data; its versions and checksum."""
        if not self.info:
            self.info = self._answer()
        return self.info

    def measure(self, algo: str, batch: int) -> dict[str, float]:
        """d3rlpy's full step of `algo` at `batch`, timed now."""
        self.ready()
        assert self.process.stdin is not None
        self.process.stdin.write(json.dumps({"algo": algo, "batch": batch}) + "\n")
        self.process.stdin.flush()
        result = self._answer()
        print(f"# d3rlpy {algo} {batch}: {result['steps_per_s']:.3g} steps/s", file=sys.stderr)
        return result

    def close(self) -> None:
        """End the child (EOF on its stdin)."""
        assert self.process.stdin is not None
        self.process.stdin.close()
        self.process.wait()


def start_d3rlpy(python: str, spec: dict[str, Any]) -> D3rlpyWorker | None:
    """The d3rlpy worker, or None when `python` is missing or cannot import d3rlpy."""
    if not (Path(python).is_file() and os.access(python, os.X_OK)):
        print(f"# d3rlpy side skipped: no interpreter at {python}", file=sys.stderr)
        return None
    probe = subprocess.run([python, "-c", "import d3rlpy"], capture_output=True, text=True)
    if probe.returncode:
        print(f"# d3rlpy side skipped: {python} cannot import d3rlpy", file=sys.stderr)
        return None
    return D3rlpyWorker(python, spec)


# --- our side: data, the masked-loop reference, the matmul floor ----------------------------------


def balanced_tasks(count: int, seed: int) -> list[Any]:
    """`count` distinct tasks (at most 256), every axis element equally often when 16 | count.

    Task i has digits (a, c, d, e) = base-4 digits of i and elements robot a, object c,
    obstacle (a + c + e) mod 4, objective (a + 2c + d) mod 4 (a bijection of the 256 tasks),
    each axis' four elements relabelled by a seeded permutation.
    """
    from compo_offline.tasks import OBJECTIVES, OBJECTS, OBSTACLES, ROBOTS, Task

    rng = np.random.default_rng(seed)
    names = [
        [axis[int(j)] for j in rng.permutation(4)]
        for axis in (ROBOTS, OBJECTS, OBSTACLES, OBJECTIVES)
    ]
    tasks = []
    for i in range(count):
        a, c, d, e = i % 4, (i // 4) % 4, (i // 16) % 4, i // 64
        digits = (a, c, (a + c + e) % 4, (a + 2 * c + d) % 4)
        tasks.append(Task(*(axis[k] for axis, k in zip(names, digits, strict=True))))
    return tasks


def build_replay(arrays: dict[str, np.ndarray], tasks: Sequence[Any]) -> Any:
    """A `Replay` over the arrays, with the store's rule for which rows are usable."""
    from compo_offline.data import Replay
    from compo_offline.data.format import valid_mask

    terminals, timeouts = arrays["terminals"], arrays["timeouts"]
    rows_per_task = len(terminals) // len(tasks)
    offsets = np.arange(len(tasks) + 1, dtype=np.int64) * rows_per_task
    valid = np.flatnonzero(valid_mask(terminals, terminals | timeouts)).astype(np.int32)
    return Replay(
        observations=arrays["observations"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminals=terminals,
        timeouts=timeouts & ~terminals,
        successes=arrays["rewards"] == 1.0,
        task_index=np.repeat(np.arange(len(tasks), dtype=np.uint8), rows_per_task),
        valid=valid,
        tasks=tuple(tasks),
        datasets=("synthetic",) * len(tasks),
        offsets=offsets,
        valid_offsets=np.searchsorted(valid, offsets).astype(np.int64),
    )


class MaskedLoopNetwork(nn.Module):
    """The plain compositional forward: for each axis, a loop over its four modules, the rows
    of each picked by a boolean mask, one `nn.Linear` chain per module (copied weights)."""

    def __init__(self, fast: Any) -> None:
        from compo_offline.tasks import COMPOSITIONAL_CHAIN

        super().__init__()
        self.layout = fast.layout
        self.action_dim = fast.action_dim
        self.out_dim = fast.out_dim
        self.output_act = fast.output_act
        self.chain = COMPOSITIONAL_CHAIN
        self.acts = nn.ModuleDict({axis: fast.stack(axis).act for axis in self.chain})
        self.blocks = nn.ModuleDict()
        for axis in self.chain:
            stack = fast.stack(axis)
            for k in range(4):
                for part in ("pre", "post"):
                    layers = nn.ModuleList(linear(s, k) for s in getattr(stack, part))
                    self.blocks[f"{axis}_{k}_{part}"] = layers

    def layers(self, axis: str, k: int, part: str) -> nn.ModuleList:
        """The `pre` or `post` layers of module `k` of `axis`."""
        return cast(nn.ModuleList, self.blocks[f"{axis}_{k}_{part}"])

    def forward(self, obs: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 93) observations [and (B, action_dim) actions] → (B, out_dim)."""
        from compo_offline.networks.compositional import MODULE_INPUTS

        prev: torch.Tensor | None = None
        for axis in self.chain:
            own = obs[:, self.layout.groups[MODULE_INPUTS[axis]]]
            if axis == "robot" and self.action_dim:
                assert action is not None, "this network needs an action"
                own = torch.cat([own, action], dim=1)
            module = obs[:, self.layout.one_hot_slice(axis)].argmax(dim=1)
            act = self.acts[axis]
            out: torch.Tensor | None = None
            for k in range(4):
                mask = module == k
                x = own[mask]
                for layer in self.layers(axis, k, "pre"):
                    x = act(layer(x))
                if prev is not None:
                    x = torch.cat([prev[mask], x], dim=1)
                post = self.layers(axis, k, "post")
                for i, layer in enumerate(post):
                    x = layer(x)
                    last = axis == self.chain[-1] and i == len(post) - 1
                    x = self.output_act(x) if last else act(x)
                if out is None:
                    out = x.new_zeros(len(obs), x.shape[1])
                out[mask] = x
            prev = out
        assert prev is not None
        return prev


def linear(stacked: Any, k: int) -> nn.Linear:
    """Module `k` of a stacked (4, in, out) layer as an `nn.Linear` with the same values."""
    _, in_features, out_features = stacked.weight.shape
    layer = nn.utils.skip_init(nn.Linear, in_features, out_features)  # draws no random numbers
    with torch.no_grad():
        layer.weight.copy_(stacked.weight[k].T)
        layer.bias.copy_(stacked.bias[k])
    return layer


@contextmanager
def masked_reference() -> Iterator[None]:
    """Agents built inside get masked-loop networks in place of every compositional one.

    The agents' own constructors run unchanged (optimisers, target copies); only the network
    factory they call is wrapped, so each reference starts from the fast network's weights.
    """
    import importlib
    from contextlib import ExitStack
    from unittest.mock import patch

    from compo_offline.algos import algorithms
    from compo_offline.networks import build_network
    from compo_offline.networks.compositional import CompositionalNetwork

    def build(*args: Any, **kwargs: Any) -> nn.Module:
        net = build_network(*args, **kwargs)
        return MaskedLoopNetwork(net) if isinstance(net, CompositionalNetwork) else net

    users = [spec.agent.__module__ for spec in algorithms().values()]
    users += ["compo_offline.networks.ensemble", "compo_offline.networks.heads"]
    with ExitStack() as stack:
        for name in users:
            module = importlib.import_module(name)
            if hasattr(module, "build_network"):
                stack.enter_context(patch.object(module, "build_network", build))
        yield


@dataclass(frozen=True)
class Layer:
    """One dense layer of a network: rows through each of its modules, shape, input gradient."""

    rows: tuple[int, ...]
    in_features: int
    out_features: int
    input_grad: bool


def network_layers(net: nn.Module, counts: dict[str, list[int]], batch: int) -> list[Layer]:
    """The layers of an MLP or compositional network, in forward order."""
    from compo_offline.networks.compositional import CompositionalNetwork
    from compo_offline.tasks import COMPOSITIONAL_CHAIN

    if isinstance(net, CompositionalNetwork):
        out = []
        for axis in COMPOSITIONAL_CHAIN:
            stack = net.stack(axis)
            for i, layer in enumerate([*stack.pre, *stack.post]):
                # a module's first layer reads only data when it is an own-input layer, or
                # when nothing comes before it in the chain; every other layer needs dX
                data_only = i == 0 and (len(stack.pre) > 0 or axis == COMPOSITIONAL_CHAIN[0])
                _, fan_in, fan_out = layer.weight.shape
                out.append(Layer(tuple(counts[axis]), fan_in, fan_out, not data_only))
        return out
    linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
    return [Layer((batch,), m.in_features, m.out_features, i > 0) for i, m in enumerate(linears)]


def forward_mms(layers: list[Layer]) -> list[tuple[int, int, int]]:
    """(M, K, N) of the forward matmuls: rows × in @ in × out per module."""
    return [(n, x.in_features, x.out_features) for x in layers for n in x.rows if n]


def backward_mms(layers: list[Layer]) -> list[tuple[int, int, int]]:
    """(M, K, N) of the backward matmuls: grad input (where needed) and grad weight."""
    out = []
    for x in reversed(layers):
        for n in x.rows:
            if n and x.input_grad:
                out.append((n, x.out_features, x.in_features))
            if n:
                out.append((x.out_features, n, x.in_features))
    return out


def update_mms(agent: Any, counts: dict[str, list[int]], batch: int) -> list[tuple[int, int, int]]:
    """The matmuls of one `update`, in the order the algorithm runs its passes."""
    from compo_offline.algos.awac import AWAC
    from compo_offline.algos.iql import IQL

    if not isinstance(agent, IQL | AWAC):
        policy = network_layers(agent.policy, counts, batch)
        return forward_mms(policy) + backward_mms(policy)
    critics = [network_layers(c, counts, batch) for c in agent.critics]
    critics_forward = [mm for c in critics for mm in forward_mms(c)]
    critics_backward = [mm for c in reversed(critics) for mm in backward_mms(c)]
    if isinstance(agent, AWAC):
        policy = network_layers(agent.policy.mean, counts, batch)
        mms = forward_mms(policy) + critics_forward  # μ(s') and the target critics, no grad
        mms += critics_forward + critics_backward + forward_mms(policy)
        mms += critics_forward * (1 + agent.cfg.n_action_samples)  # Q(s, a) and V(s), no grad
        return mms + backward_mms(policy)
    value = network_layers(agent.value, counts, batch)
    policy = network_layers(agent.policy.mean, counts, batch)
    mms = critics_forward + forward_mms(value)  # target critics (same shapes) and V(s'), no grad
    mms += critics_forward + forward_mms(value)
    mms += backward_mms(value) + critics_backward
    mms += forward_mms(value)  # V(s) for the advantage weights, no grad
    return mms + forward_mms(policy) + backward_mms(policy)


def time_mms(
    mms: list[tuple[int, int, int]], dtype: torch.dtype, repeats: int, device: str = "cpu"
) -> float:
    """Median seconds of the matmul sequence as bare `torch.mm` calls (one warm-up run)."""
    operands = {
        s: (
            torch.randn(s[0], s[1], dtype=dtype, device=device),
            torch.randn(s[1], s[2], dtype=dtype, device=device),
            torch.empty(s[0], s[2], dtype=dtype, device=device),
        )
        for s in set(mms)
    }
    calls = [operands[s] for s in mms]

    def run() -> None:
        for a, b, c in calls:
            torch.mm(a, b, out=c)
        if device != "cpu":
            torch.cuda.synchronize()

    run()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def peak_gflops(dtype: torch.dtype, device: str = "cpu", n: int = 2048, repeats: int = 5) -> float:
    """GFLOP/s of an n³ torch.mm with one thread (median of `repeats`)."""
    seconds = time_mms([(n, n, n)], dtype, repeats, device)
    return 2 * n**3 / seconds / 1e9


def bf16_is_native(device: str) -> tuple[bool, str]:
    """Whether bf16 matmuls run at least at a quarter of fp32's rate, and the probe's words.

    CPUs without bf16 instructions (no AVX512-BF16 or AMX) emulate it about 50-80× slower than
    fp32; timing bf16 steps there takes hours and says nothing about autocast, so it is skipped.
    """
    fp32, bf16 = (
        peak_gflops(dt, device, n=256, repeats=3) for dt in (torch.float32, torch.bfloat16)
    )
    words = f"256³ mm: bf16 {bf16:.1f} vs fp32 {fp32:.1f} GFLOP/s"
    return bf16 >= fp32 / 4, words


def module_counts(batch: Any) -> dict[str, list[int]]:
    """Rows of each axis' four modules in a sampled batch (argmax of the one-hot blocks)."""
    from compo_offline.tasks import COMPOSITIONAL_CHAIN, observation_layout

    layout = observation_layout(True)
    obs = np.asarray(batch.observations)
    return {
        axis: np.bincount(obs[:, layout.one_hot_slice(axis)].argmax(1), minlength=4).tolist()
        for axis in COMPOSITIONAL_CHAIN
    }


def check_reference(cfg: Any, replay: Any, seed: int) -> float:
    """Largest relative difference between the fast and masked-loop agents' first-step losses."""
    from compo_offline.algos import TensorBatch, build_algorithm
    from compo_offline.data import Sampler, TensorSampler

    cpu = torch.device("cpu")
    batch = TensorBatch(**TensorSampler(Sampler(replay, batch_size=1024, seed=seed), cpu).sample())
    torch.manual_seed(seed)
    fast = build_algorithm(cfg, OBS_DIM, ACTION_DIM, cpu).update(batch)
    torch.manual_seed(seed)
    with masked_reference():
        agent = build_algorithm(cfg, OBS_DIM, ACTION_DIM, cpu)
    ref = agent.update(batch)
    return max(abs(fast[k] - ref[k]) / max(abs(fast[k]), 1e-12) for k in fast)


def measure_ours(
    args: argparse.Namespace, replay: Any, algo: str, batch: int
) -> dict[str, dict[str, float] | None]:
    """Full steps of one algorithm at one batch size: fp32, bf16, masked reference, floors."""
    from compo_offline.algos import build_algorithm
    from compo_offline.config import compose
    from compo_offline.data import Sampler, TensorSampler
    from compo_offline.train import update_step

    cfg = compose("train", [f"algo={algo}"])
    device = torch.device(args.device)
    timing = timing_for(batch, args.quick, args.seconds)
    out: dict[str, dict[str, float] | None] = {}
    cases = (
        ["fp32"] + (["bf16"] if args.bf16 else []) + (["masked"] if algo.startswith("cp_") else [])
    )
    for case in cases:
        torch.manual_seed(args.seed)
        with masked_reference() if case == "masked" else nullcontext():
            agent = build_algorithm(cfg, OBS_DIM, ACTION_DIM, device)
        sampler = TensorSampler(Sampler(replay, batch_size=batch, seed=args.seed), device)
        autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=case == "bf16")

        def step(agent: Any = agent, sampler: Any = sampler, autocast: Any = autocast) -> None:
            update_step(agent, sampler, autocast)

        out[case] = measure(step, timing)
        rate = out[case]["steps_per_s"]  # type: ignore[index]
        print(f"# ours {algo} {batch} {case}: {rate:.3g} steps/s", file=sys.stderr, flush=True)
        if case == "fp32" and algo in FLOOR_ALGOS:
            counts = module_counts(sampler.sampler.sample())
            mms = update_mms(agent, counts, batch)
        del agent, sampler
    if algo not in FLOOR_ALGOS:
        return out
    repeats = 1 if args.quick else (5 if batch <= 8192 else 2)
    out["floor"] = {
        "gflop": sum(2 * m * k * n for m, k, n in mms) / 1e9,
        "mm_calls": len(mms),
        "fp32_s": time_mms(mms, torch.float32, repeats, args.device),
        "bf16_s": time_mms(mms, torch.bfloat16, repeats, args.device) if args.bf16 else math.nan,
        "padding": padding_factor(counts) if algo.startswith("cp_") else 1.0,
    }
    return out


def padding_factor(counts: dict[str, list[int]]) -> float:
    """Rows the padded (4, max rows) layout computes over the batch's rows, averaged over axes."""
    factors = [4 * max(c) / sum(c) for c in counts.values()]
    return sum(factors) / len(factors)


# --- report ---------------------------------------------------------------------------------------


def machine() -> str:
    """CPU model, cores and memory (Linux /proc), else the platform's words."""
    model = platform.processor() or platform.machine()
    memory = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            model = next(x.split(":", 1)[1].strip() for x in f if x.startswith("model name"))
        with open("/proc/meminfo", encoding="ascii") as f:
            kib = int(next(line.split()[1] for line in f if line.startswith("MemTotal")))
        memory = f", {kib / 2**20:.0f} GiB"
    except (OSError, StopIteration, ValueError):
        pass
    return f"{model}, {os.cpu_count()} cores{memory}"


def rate(x: float | None) -> str:
    """Steps per second with about three significant digits."""
    if x is None:
        return "—"
    return (
        f"{x:.0f}" if x >= 100 else f"{x:.1f}" if x >= 10 else f"{x:.2f}" if x >= 1 else f"{x:.3f}"
    )


def target_cell(algo: str, batch: int, ours: float, anchor: float | None) -> str:
    """Whether the issue's target for this row is met, or — where it sets none."""
    if algo in TARGET_VS_D3RLPY and batch >= 8192:
        need = TARGET_VS_D3RLPY[algo]
        if anchor is None:
            return f"≥ {need}× d3rlpy: no anchor"
        return f"≥ {need}× d3rlpy: {'met' if ours >= need * anchor else 'MISSED'}"
    if algo in TARGET_CP and batch == 8192:
        need = TARGET_CP[algo]
        return f"≥ {need}/s: {'met' if ours >= need else 'MISSED'}"
    return "—"


def report(
    args: argparse.Namespace,
    ours: dict[str, dict[str, Any]],
    d3: dict[str, Any] | None,
    info: dict[str, Any],
) -> None:
    """Print the header and the two Markdown tables."""
    load = ", ".join(f"{x:.2f}" for x in info["load"])
    d3_words = (
        f"d3rlpy {d3['version']} (torch {d3['torch']}, numpy {d3['numpy']}; same data: "
        f"{'yes' if d3['checksum'] == info['checksum'] else 'NO, checksums differ'})"
        if d3
        else f"d3rlpy: {info['d3rlpy_note']}"
    )
    print(f"# bench_train  {date.today()}  {machine()}  ours on {args.device}")
    print(
        f"# python {platform.python_version()}  torch {torch.__version__}  "
        f"numpy {np.__version__}  threads 1  {d3_words}"
    )
    print(
        f"# data: {len(info['tasks'])} tasks × {args.rows_per_task:,} rows (seed {args.seed}), "
        f"{info['draw']}; load average at start {load}"
    )
    bf16_peak = (
        f"bf16 {info['peak_bf16']:.0f} GFLOP/s"
        if args.bf16
        else f"bf16 not timed ({info['bf16_note']})"
    )
    print(f"# peak 2048³ torch.mm, 1 thread: fp32 {info['peak_fp32']:.0f} GFLOP/s, {bf16_peak}")
    for algo, diff in info["reference_check"].items():
        print(f"# masked reference {algo}: first-step losses within {diff:.1e} (relative) of ours")
    print("# full step = train.update_step, sample + update (d3rlpy: its sample + update);")
    print("# median steps/s; floor fraction = bare torch.mm time of the update's matmuls / step")
    print()
    print(
        "| algo | batch | ours fp32 | ours bf16 | d3rlpy 2.8.1 | ours / d3rlpy | masked ref | "
        "ours / masked | fp32 floor fraction | target (fp32) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for key, r in ours.items():
        algo, batch_text = key.split("/")
        batch = int(batch_text)
        fp32 = r["fp32"]["steps_per_s"]
        base = algo.removeprefix("cp_")
        anchor_result = (d3 or {}).get("results", {}).get(f"{base}/{batch}")
        anchor = anchor_result["steps_per_s"] if anchor_result and base == algo else None
        if base != algo:
            paper = PAPER_CP.get(algo, {}).get(batch)
            d3_cell = "n/a (MLP only)"
            ratio_cell = f"{fp32 / paper:.2f}× paper code*" if paper else "—"
        elif d3 is None:
            d3_cell, ratio_cell = "skipped", "—"
        else:
            d3_cell, ratio_cell = rate(anchor), f"{fp32 / anchor:.2f}×" if anchor else "—"
        masked = r.get("masked")
        masked_cells = (
            (rate(masked["steps_per_s"]), f"{fp32 / masked['steps_per_s']:.2f}×")
            if masked
            else ("—", "—")
        )
        fraction = r["floor"]["fp32_s"] * fp32 if r.get("floor") else math.nan
        bf16_rate = r["bf16"]["steps_per_s"] if r.get("bf16") else None
        print(
            f"| {algo} | {batch:,} | {rate(fp32)} | {rate(bf16_rate)} | "
            f"{d3_cell} | {ratio_cell} | {masked_cells[0]} | {masked_cells[1]} | "
            f"{fraction:.2f} | {target_cell(algo, batch, fp32, anchor)} |"
        )
    print()
    print(
        "| algo | batch | matmul GFLOP / step | mm calls | padding × | fp32 floor ms | "
        "ours fp32 ms | bf16 floor ms | ours bf16 ms | bf16 floor fraction | timed steps |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for key, r in ours.items():
        algo, batch_text = key.split("/")
        if not r.get("floor"):
            continue
        floor, fp32, bf16 = r["floor"], r["fp32"], r.get("bf16")
        steps = "/".join(str(r[c]["steps"]) for c in ("fp32", "bf16", "masked") if r.get(c))
        bf16_cells = (
            f"{floor['bf16_s'] * 1e3:.1f} | {bf16['median_s'] * 1e3:.1f} | "
            f"{floor['bf16_s'] / bf16['median_s']:.2f}"
            if bf16
            else "— | — | —"
        )
        print(
            f"| {algo} | {int(batch_text):,} | {floor['gflop']:.2f} | {floor['mm_calls']} | "
            f"{floor['padding']:.2f} | {floor['fp32_s'] * 1e3:.1f} | "
            f"{fp32['median_s'] * 1e3:.1f} | {bf16_cells} | {steps} |"
        )
    print()
    print(
        "# padding ×: rows the fast network's padded (4, max rows) bmm computes / batch rows; "
        "timed steps: fp32/bf16[/masked]"
    )
    print(
        "# quoted anchors (this machine class, not measured here): d3rlpy 2.8.1 BC 69 / 4.8 / "
        "0.65 at 1024 / 8192 / 57344, IQL 16.8 / 2.0; paper's d3rlpy-1.1.1 code CP-BC 40.5 / "
        "7.5, CP-IQL 6.1 / 1.4 at 1024 / 8192; * = ratio to that quoted paper-code figure"
    )


# --- main -----------------------------------------------------------------------------------------


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smoke run: one step per case")
    parser.add_argument("--batches", type=int, nargs="+", default=list(BATCHES))
    parser.add_argument("--algos", nargs="+", choices=ALGOS, default=list(ALGOS))
    parser.add_argument("--d3rlpy-python", default=DEFAULT_D3RLPY, help="interpreter with d3rlpy")
    parser.add_argument("--seconds", type=float, default=5.0, help="least timed seconds a case")
    parser.add_argument("--tasks", type=int, default=32)
    parser.add_argument("--rows-per-task", type=int, default=25_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--random-tasks", action="store_true", help="a seeded random draw, not balanced tasks"
    )
    parser.add_argument("--json", type=Path, help="also write the raw results here")
    parser.add_argument("--device", default="cpu", help="torch device of our agents (d3rlpy: cpu)")
    parser.add_argument("--no-bf16", dest="bf16", action="store_false", help="fp32 steps only")
    parser.add_argument(
        "--force-bf16", action="store_true", help="time bf16 even where the device emulates it"
    )
    parser.add_argument("--d3rlpy-child", help=argparse.SUPPRESS)  # JSON spec, in the d3rlpy venv
    args = parser.parse_args(argv)
    if args.quick and args.rows_per_task == parser.get_default("rows_per_task"):
        args.rows_per_task = 2_000
    return args


def main(argv: Sequence[str] | None = None) -> None:
    """Time ours and, right after each row, d3rlpy in its own interpreter; print the tables."""
    args = parse_args(argv)
    if args.d3rlpy_child:
        d3rlpy_child(json.loads(args.d3rlpy_child))
        return

    from compo_offline.config import compose
    from compo_offline.tasks import observation_layout

    torch.set_num_threads(1)
    started = time.perf_counter()
    load = os.getloadavg()
    layout = observation_layout(True)
    if args.random_tasks:
        from compo_offline.tasks import all_tasks

        picks = np.random.default_rng(args.seed).choice(256, args.tasks, replace=False)
        tasks = [all_tasks()[int(i)] for i in sorted(picks)]
    else:
        tasks = balanced_tasks(args.tasks, args.seed)
    task_ids = np.asarray([layout.encode_task(t) for t in tasks], np.float32)
    id_start = layout.task_id_slice.start
    spec = {
        "seed": args.seed,
        "task_ids": task_ids.tolist(),
        "id_start": id_start,
        "rows": args.rows_per_task,
        "quick": args.quick,
        "seconds": args.seconds,
    }
    anchored = [a for a in args.algos if a in TARGET_VS_D3RLPY]
    worker = start_d3rlpy(args.d3rlpy_python, spec) if anchored else None
    anchors: dict[str, dict[str, float]] = {}
    ours: dict[str, dict[str, Any]] = {}
    try:
        arrays = synthetic_arrays(args.seed, task_ids, id_start, args.rows_per_task)
        digest = checksum(arrays)
        replay = build_replay(arrays, tasks)
        hello = worker.ready() if worker else None  # its data is built: nothing else runs now
        bf16_note = "--no-bf16"
        if args.bf16:
            native, bf16_note = bf16_is_native(args.device)
            if not native and not args.force_bf16:
                args.bf16 = False
                bf16_note = f"emulated on this device, {bf16_note}; --force-bf16 times it anyway"
        if not args.bf16:
            print(f"# bf16 not timed: {bf16_note}", file=sys.stderr, flush=True)
        peak = {
            "fp32": peak_gflops(torch.float32, args.device),
            "bf16": peak_gflops(torch.bfloat16, args.device) if args.bf16 else math.nan,
        }
        reference_check = {
            algo: check_reference(compose("train", [f"algo={algo}"]), replay, args.seed)
            for algo in args.algos
            if algo.startswith("cp_")
        }
        for algo in args.algos:
            for batch in args.batches:
                ours[f"{algo}/{batch}"] = measure_ours(args, replay, algo, batch)
                if worker and algo in anchored:
                    anchors[f"{algo}/{batch}"] = worker.measure(algo, batch)
    finally:
        if worker:
            worker.close()
    d3 = {**hello, "results": anchors} if hello else None
    info = {
        "tasks": [t.name for t in tasks],
        "draw": "random task draw" if args.random_tasks else "every axis element equally often",
        "checksum": digest,
        "load": load,
        "peak_fp32": peak["fp32"],
        "peak_bf16": peak["bf16"],
        "bf16_note": bf16_note,
        "reference_check": reference_check,
        "d3rlpy_note": "skipped" if anchored else "not run (no bc or iql asked)",
    }
    report(args, ours, d3, info)
    minutes = (time.perf_counter() - started) / 60
    print(
        f"# total {minutes:.1f} min; load average at end "
        + ", ".join(f"{x:.2f}" for x in os.getloadavg()),
        file=sys.stderr,
    )
    if args.json:
        args.json.write_text(json.dumps({"ours": ours, "d3rlpy": d3, "info": info}, indent=2))


if __name__ == "__main__":
    main()
