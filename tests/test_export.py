"""``echop export``: the ONNX graph agrees with PyTorch under onnxruntime on real samples (with and without a
previous BEV), the torch.export program too, and a checkpoint that is not a camera model is refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from echop import cli
from echop.config import load
from echop.export import INPUTS, InferenceStep, check_onnx, export, load_for_export, step_inputs
from echop.train import train


@pytest.fixture(scope="module")
def checkpoint(infos, tmp_path_factory):
    run = tmp_path_factory.mktemp("export_run")
    cfg = load("tiny", None, [f"train_infos={infos[2]['train']}", f"run_dir={run}", "max_steps=2"])
    return train(cfg, log=lambda *_: None)["last_checkpoint"]


def test_onnx_matches_pytorch_on_real_samples_with_and_without_a_previous_bev(checkpoint, infos, tmp_path, capsys):
    out = tmp_path / "echop.onnx"
    assert cli.main(["export", "--checkpoint", checkpoint, "--out", str(out), "--check", str(infos[2]["val"]),
                     "--check-samples", "4"]) == 0
    assert out.stat().st_size > 1e6 and not list(tmp_path.glob(".partial-*"))
    report = check_onnx(str(out), *load_for_export(checkpoint), str(infos[2]["val"]), samples=4)
    assert report["samples"] == 4
    assert report["max_abs_diff"]["traj (m)"] <= 1e-4 and report["max_abs_diff"]["bev"] <= 1e-3, report
    # The graph honours prev_exists: the same frame with and without the previous BEV plans differently, as in PyTorch.
    import onnxruntime as ort

    from echop.data.dataset import PlanningDataset, collate
    from echop.data.infos import load_infos

    model, _ = load_for_export(checkpoint)
    val, _ = load_infos(infos[2]["val"])
    ds = PlanningDataset(val, load("tiny").data, train=False, indices=[1])
    batch = collate([ds[0]])
    prev = torch.randn(1, model.cfg.bev_h * model.cfg.bev_w, model.cfg.dim)
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        for exists in (True, False):
            args = list(step_inputs(model, batch, prev))
            args[4] = torch.tensor([exists])
            expect = InferenceStep(model)(*args)[0].numpy()
            got = session.run(["traj"], {k: v.numpy() for k, v in zip(INPUTS, args)})[0]
            np.testing.assert_allclose(got, expect, atol=1e-4)
            if exists:
                with_prev = got
    assert np.abs(with_prev - got).max() > 1e-3  # the previous BEV matters, and is ignored when flagged absent


def test_torch_export_program_matches_eager(checkpoint, tmp_path):
    model, _ = load_for_export(checkpoint)
    path = export(model, str(tmp_path / "echop.pt2"), "torch-export")
    program = torch.export.load(str(path))
    from echop.export import example_inputs

    args = example_inputs(model)
    with torch.no_grad():
        expect = InferenceStep(model)(*args)
    got = program.module()(*args)
    for a, b in zip(got, expect):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=0)


def test_an_ego_status_checkpoint_is_refused(infos, tmp_path, capsys):
    cfg = load("tiny", None, [f"train_infos={infos[2]['train']}", f"run_dir={tmp_path / 'mlp'}", "max_steps=1",
                              "planner=ego_mlp"])
    ckpt = train(cfg, log=lambda *_: None)["last_checkpoint"]
    assert cli.main(["export", "--checkpoint", ckpt, "--out", str(tmp_path / "m.onnx")]) == 2
    assert "not a camera model" in capsys.readouterr().err and not (tmp_path / "m.onnx").exists()
    # A camera model whose head reads the ego status (model.ego_in_head) is refused too: the step has no such input.
    cfg = load("tiny", None, [f"train_infos={infos[2]['train']}", f"run_dir={tmp_path / 'head'}", "max_steps=1",
                              "model.ego_in_head=true"])
    ckpt = train(cfg, log=lambda *_: None)["last_checkpoint"]
    assert cli.main(["export", "--checkpoint", ckpt, "--out", str(tmp_path / "h.onnx")]) == 2
    assert "ego_in_head" in capsys.readouterr().err and not (tmp_path / "h.onnx").exists()
