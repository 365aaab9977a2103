"""The dataset table: every reader of dataset names agrees with it."""

from __future__ import annotations

import pytest

from compo_offline.collect import COLLECTORS
from compo_offline.config import ConfigError, compose
from compo_offline.data import canonical_dataset
from compo_offline.datasets import DATASETS, NAMES, find_dataset, spellings
from compo_offline.resources import conf_dir


def test_the_config_group_offers_exactly_the_table() -> None:
    assert sorted(p.stem for p in (conf_dir() / "dataset").glob("*.yaml")) == sorted(NAMES)


@pytest.mark.parametrize("dataset", DATASETS, ids=lambda d: d.name)
def test_each_dataset_composes_with_its_folder_and_is_found_by_every_spelling(dataset) -> None:
    cfg = compose("collect" if dataset.behaviour else "train", [f"dataset={dataset.name}"])
    assert (cfg.dataset.name, cfg.dataset.folder) == (dataset.name, dataset.folder)
    if dataset.behaviour is not None:
        assert cfg.behaviour.kind == COLLECTORS[dataset.name] == dataset.behaviour
    for spelling in spellings(dataset):
        assert find_dataset(spelling) == dataset
        assert canonical_dataset(spelling) == dataset.folder


def test_the_published_folder_names_and_aliases() -> None:
    replay = find_dataset("med-replay-subs")
    assert replay is not None and spellings(replay) == (
        "medium-replay-subsampled", "medium-replay", "med-replay-subs",
    )  # fmt: skip
    assert find_dataset("medium_replay") is None
    assert set(COLLECTORS) == {"expert", "medium", "medium-replay", "warmstart", "scripted"}


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("dataset.folder=elsewhere", "unknown config key 'dataset.folder' in dataset; valid: name"),
        ("+dataset.folder=elsewhere", "dataset.folder='elsewhere': the folder of dataset expert is expert"),
        ("dataset.name=medium-replay-subsampled", "dataset.name='medium-replay-subsampled'; valid: expert, medium"),
        ("dataset.name=mine", "dataset.name='mine'; valid: expert, medium, medium-replay, warmstart"),
    ],
)  # fmt: skip
def test_the_folder_comes_from_the_table_only(override: str, message: str) -> None:
    with pytest.raises(ConfigError) as err:
        compose("train", [override])
    assert str(err.value).startswith(message) and "\n" not in str(err.value)
