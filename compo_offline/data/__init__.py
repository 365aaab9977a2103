"""The dataset store, the project's only h5py user: writer, reader, verify, sampler, export.

Files live at `<root>/<dataset>/<Robot>_<Object>_<Obstacle>_<Objective>/data.hdf5`, with a
`meta.json` beside those this project writes (`layout` lists the published variants it reads).
Training loads tasks with `load_tasks` into one `Replay` and draws batches with a `Sampler`
(as tensors on the training device through a `TensorSampler`);
collection writes with a `DatasetWriter`; `verify_path`, `run_data_info` and
`run_data_export` back `compo data verify|info|export`.
"""

from compo_offline.data.export import run_data_export
from compo_offline.data.format import DatasetError, Problem
from compo_offline.data.info import run_data_info
from compo_offline.data.layout import DATASETS, canonical_dataset, find_task_file, task_dir
from compo_offline.data.replay import Replay, load_tasks
from compo_offline.data.sampler import PER_TASK_BATCH, Batch, Sampler, TensorSampler
from compo_offline.data.verify import Verification, verify_path
from compo_offline.data.writer import DatasetWriter

__all__ = [
    "DATASETS",
    "PER_TASK_BATCH",
    "Batch",
    "DatasetError",
    "DatasetWriter",
    "Problem",
    "Replay",
    "Sampler",
    "TensorSampler",
    "Verification",
    "canonical_dataset",
    "find_task_file",
    "load_tasks",
    "run_data_export",
    "run_data_info",
    "task_dir",
    "verify_path",
]
