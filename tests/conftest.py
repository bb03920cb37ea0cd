"""Shared fixtures: a tiny synthetic nuScenes dataset, generated once per test session."""

from __future__ import annotations

import pytest

from echop.synth.generate import SynthConfig, generate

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
