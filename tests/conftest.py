"""Shared fixtures: a tiny synthetic nuScenes dataset, generated once per test session."""

from __future__ import annotations

import os

import pytest
import torch

from echop.synth.generate import SynthConfig, generate

if "PYTEST_XDIST_WORKER_COUNT" in os.environ:  # pytest -n K: the cores shared among the K workers
    torch.set_num_threads(max(1, torch.get_num_threads() // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))

TINY = dict(scenes=4, seed=3, keyframes=10, width=320, height=180, workers=2)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Four scenes (one per scenario family), 10 keyframes each, 320x180 images. Returns (root, summary)."""
    root = tmp_path_factory.mktemp("synth") / "nuscenes"
    summary = generate(SynthConfig(out=str(root), **TINY))
    return root, summary


@pytest.fixture(scope="session")
def nusc(tiny_dataset):
    from nuscenes.nuscenes import NuScenes

    root, summary = tiny_dataset
    return NuScenes(summary["version"], str(root), verbose=False)


@pytest.fixture(scope="session")
def infos(tiny_dataset, tmp_path_factory):
    """Planning infos of the tiny dataset: (train infos, val infos, {split: pickle path})."""
    from echop.data.infos import load_infos
    from echop.data.prepare import prepare

    root, summary = tiny_dataset
    out = tmp_path_factory.mktemp("infos") / "infos_{split}.pkl"
    paths = prepare(str(root), summary["version"], str(out), log=lambda *_: None)
    train, _ = load_infos(paths["train"], str(root))
    val, _ = load_infos(paths["val"], str(root))
    return train, val, paths
