"""Training: exact resume, non-finite losses, checkpoints, config overrides, DDP over gloo."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch

from echop import cli
from echop.config import load
from echop.checkpoint import CheckpointError, load_checkpoint
from echop.train import NonFiniteLoss, lr_factor, shard_sampler, train


def _cfg(infos, run_dir, *extra):
    return load("tiny", None, [f"train_infos={infos}", f"run_dir={run_dir}", "data.photometric=true", *extra])


@pytest.fixture(scope="module")
def train_infos(infos):
    return str(infos[2]["train"])


@pytest.mark.parametrize("stop, end, extra", [(2, 4, []), (3, 6, ["subset=4", "workers=2"])],
                         ids=["mid-epoch", "across an epoch boundary, with loader workers"])
def test_resume_is_exact(train_infos, tmp_path, stop, end, extra):
    straight = train(_cfg(train_infos, tmp_path / "a", f"max_steps={end}", "save_every=2", *extra), log=lambda *_: None)
    first = train(_cfg(train_infos, tmp_path / "b", f"max_steps={stop}", *extra), log=lambda *_: None)
    resumed = train(_cfg(train_infos, tmp_path / "b", f"max_steps={end}", *extra), resume=first["last_checkpoint"],
                    log=lambda *_: None)
    assert [h["total"] for h in straight["losses"]] == [h["total"] for h in first["losses"] + resumed["losses"]]
    a, b = load_checkpoint(straight["last_checkpoint"]), load_checkpoint(resumed["last_checkpoint"])
    assert a["step"] == b["step"] == end and b["epoch"] == (1 if extra else 0)
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    for k in a["ema"]:
        assert torch.equal(a["ema"][k], b["ema"][k]), k
    assert a["config"]["model"]["dim"] == 128  # the config travels inside the checkpoint


def test_bad_checkpoints(train_infos, tmp_path):
    run = train(_cfg(train_infos, tmp_path / "r", "max_steps=1"), log=lambda *_: None)
    good = run["last_checkpoint"]
    data = open(good, "rb").read()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        train(_cfg(train_infos, tmp_path / "r"), resume=str(truncated))
    with pytest.raises(CheckpointError, match="another model config"):
        train(_cfg(train_infos, tmp_path / "r", "model.num_tokens=4"), resume=good)
    assert load_checkpoint(good)["step"] == 1  # untouched


def test_non_finite_losses_stop_training_and_keep_the_last_checkpoint(train_infos, tmp_path):
    run = train(_cfg(train_infos, tmp_path / "n", "max_steps=1"), log=lambda *_: None)
    before = open(run["last_checkpoint"], "rb").read()
    data = pickle.loads(open(train_infos, "rb").read())
    for info in data["infos"]:
        info["gt_ego_fut_trajs"] = np.full((6, 2), np.nan, np.float32)
    bad = tmp_path / "nan_infos.pkl"
    bad.write_bytes(pickle.dumps(data))
    with pytest.warns(UserWarning, match="non-finite loss .* samples"), pytest.raises(NonFiniteLoss, match="2 non-finite"):
        train(_cfg(str(bad), tmp_path / "n", "max_nonfinite=2"), resume=run["last_checkpoint"], log=lambda *_: None)
    assert open(run["last_checkpoint"], "rb").read() == before


def test_schedule_and_config_errors(capsys):
    cfg = load("paper")
    assert lr_factor(0, 0, cfg) == pytest.approx(1 / 3)
    assert lr_factor(500, 0, cfg) == pytest.approx(1.0)
    assert lr_factor(10_000, 12, cfg) == pytest.approx(1e-3)
    assert lr_factor(10_000, 6, cfg) == pytest.approx(1e-3 + (1 - 1e-3) / 2)
    with pytest.raises(KeyError, match="unknown config key 'optim.learning_rate'"):
        load("tiny", None, ["optim.learning_rate=1"])
    assert cli.main(["train", "--preset", "tiny", "model.foo=1"]) == 2
    assert "unknown config key 'model.foo'" in capsys.readouterr().err
    assert load("tiny", None, ["model.cfc=false", "optim.lr=1e-3"]).model.cfc is False


def test_ddp_shards_are_disjoint_and_cover_one_processs_order():
    for size in (7, 8):
        one = list(shard_sampler(size, 1, 0, seed=3, epoch=2))
        shards = [list(shard_sampler(size, 2, r, seed=3, epoch=2)) for r in range(2)]
        assert sorted(one) == list(range(size)) and one != list(range(size))  # shuffled
        if size % 2 == 0:
            assert not set(shards[0]) & set(shards[1]) and sorted(shards[0] + shards[1]) == list(range(size))
        for k in range(size // 2):  # step k of the two ranks = the k-th pair of one process's order (an odd
            # size pads the last step by repeating one process's first sample)
            assert [shards[0][k], shards[1][k]] == one[2 * k: 2 * k + 2]
    assert list(shard_sampler(8, 2, 0, seed=3, epoch=2)) != list(shard_sampler(8, 2, 0, seed=3, epoch=3))


def test_ddp_two_processes_at_batch_one_equal_one_process_at_batch_two(train_infos, tmp_path):
    """Two gloo ranks, batch 1 each, average their gradients: after 3 steps their weights equal one process's at
    batch 2 (the samples of a step are the same pair, and every loss is a mean over samples). Fails if the ranks
    trained on the same shard, or if DDP did not average."""
    common = ["subset=4", "max_steps=3", "data.photometric=true"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29533", "-m", "echop.cli",
           "train", "--preset", "tiny", f"train_infos={train_infos}", f"run_dir={tmp_path / 'ddp'}", "batch_size=1", *common]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    ddp = load_checkpoint(sorted((tmp_path / "ddp" / "checkpoints").glob("step_*.pt"))[-1])
    single = load_checkpoint(train(_cfg(train_infos, tmp_path / "one", "batch_size=2", *common), log=lambda *_: None)
                             ["last_checkpoint"])
    alone = load_checkpoint(train(_cfg(train_infos, tmp_path / "alone", "batch_size=1", *common), log=lambda *_: None)
                            ["last_checkpoint"])
    assert ddp["step"] == single["step"] == 3
    trained = [k for k in single["model"] if not torch.equal(single["model"][k], alone["model"][k])]
    assert len(trained) > 10
    # Within fp32 tolerance: gloo sums the gradients in another order than a batch of two does, and AdamW divides
    # each gradient by its own magnitude, so elements whose exact gradient is zero (the attention key biases: a
    # softmax ignores them) take rounding-noise steps of up to a learning rate. Count the elements that moved.
    moved = lambda a, b: sum(int(((a[k] - b[k]).abs() > 1e-6).sum()) for k in b)
    worst = max(float((ddp["model"][k] - single["model"][k]).abs().max()) for k in single["model"])
    apart = max(float((alone["model"][k] - single["model"][k]).abs().max()) for k in trained)
    n_ddp, n_alone = moved(ddp["model"], single["model"]), moved(alone["model"], single["model"])
    assert n_ddp < 0.01 * n_alone, (n_ddp, n_alone)
    assert worst < 0.25 * apart, (worst, apart)


def test_eval_writes_predictions_metrics_and_consistency(train_infos, infos, tmp_path, capsys):
    run = train(_cfg(train_infos, tmp_path / "e", "max_steps=1"), log=lambda *_: None)
    val = str(infos[2]["val"])
    assert cli.main(["eval", "--checkpoint", run["last_checkpoint"], "--infos", val, "--out", str(tmp_path / "ev")]) == 0
    printed = capsys.readouterr().out
    assert "| EchoP | UniAD (at step) |" in printed and "constant velocity" in printed and "L_curbev" in printed
    import json

    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    n_valid = sum(bool(i["fut_valid_flag"]) for i in infos[1])
    assert m["model"]["num_samples"] == n_valid and m["L_curbev"] > 0 and 0 < m["bev_spread"] < 1
    assert sum(c["num_samples"] for c in m["per_command"].values()) == n_valid
    with np.load(tmp_path / "ev" / "predictions.npz") as f:
        from echop.metrics import score

        assert score({k: f[k] for k in f.files})["vad"] == m["model"]["vad"]
    # The constant-velocity baseline is exact on a straight constant-speed future, so it must beat a
    # barely trained model on L2.
    assert m["constant_velocity"]["vad"]["L2"]["avg"] < m["model"]["vad"]["L2"]["avg"]
    # Released weights (.safetensors, no pickle) plan exactly as the checkpoint's EMA weights.
    weights = tmp_path / "w" / "echop.safetensors"
    assert cli.main(["export-weights", "--checkpoint", run["last_checkpoint"], "--out", str(weights)]) == 0
    assert cli.main(["eval", "--checkpoint", str(weights), "--infos", val, "--out", str(tmp_path / "ew")]) == 0
    with np.load(tmp_path / "ev" / "predictions.npz") as a, np.load(tmp_path / "ew" / "predictions.npz") as b:
        np.testing.assert_array_equal(a["pred_traj"], b["pred_traj"])
    # --compile (backbone and encoder through torch.compile, weights frozen) plans as the eager model.
    from torch._dynamo.utils import counters

    graphs = counters["stats"]["unique_graphs"]
    assert cli.main(["eval", "--checkpoint", str(weights), "--infos", val, "--out", str(tmp_path / "ec"), "--compile"]) == 0
    assert counters["stats"]["unique_graphs"] > graphs  # it did compile
    with np.load(tmp_path / "ew" / "predictions.npz") as a, np.load(tmp_path / "ec" / "predictions.npz") as b:
        np.testing.assert_allclose(b["pred_traj"], a["pred_traj"], atol=1e-4, rtol=0)
    # --amp bf16: the forward under CPU bf16 autocast plans near the float32 plans, not equal to them.
    assert cli.main(["eval", "--checkpoint", str(weights), "--infos", val, "--out", str(tmp_path / "eb"), "--amp", "bf16",
                     "--max-samples", "4"]) == 0
    assert json.loads((tmp_path / "eb" / "metrics.json").read_text())["amp"] == "bf16"
    with np.load(tmp_path / "ew" / "predictions.npz") as a, np.load(tmp_path / "eb" / "predictions.npz") as b:
        fp32, bf16 = a["pred_traj"][:4], b["pred_traj"]
        assert not np.array_equal(bf16, fp32)
        np.testing.assert_allclose(bf16, fp32, atol=0.05 * np.abs(fp32).max(), rtol=0)
    assert cli.main(["export-weights", "--checkpoint", run["last_checkpoint"], "--out", str(tmp_path / "w.pt")]) == 2
    for bad in (["--max-samples", "-1"], ["--subset", "-2"]):
        assert cli.main(["eval", "--checkpoint", str(weights), "--infos", val, "--out", str(tmp_path / "x"), *bad]) == 2
    data = pickle.loads(open(val, "rb").read())
    ends = tmp_path / "scene_ends.pkl"  # only keyframes without a complete future
    ends.write_bytes(pickle.dumps({**data, "infos": [i for i in data["infos"] if not i["fut_valid_flag"]]}))
    capsys.readouterr()
    assert cli.main(["eval", "--checkpoint", str(weights), "--infos", str(ends), "--out", str(tmp_path / "x")]) == 2
    assert "nothing to score" in capsys.readouterr().err and not (tmp_path / "x").exists()
    (tmp_path / "bad.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}garbage")
    capsys.readouterr()
    assert cli.main(["eval", "--checkpoint", str(tmp_path / "bad.safetensors"), "--infos", val]) == 2
    assert "bad.safetensors" in capsys.readouterr().err


def test_donor_permutation_is_fixed_and_takes_each_donor_from_another_scene():
    from echop.evaluate import donor_permutation

    scenes = ["a"] * 5 + ["b"] * 3 + ["c"] * 4  # no scene holds more than half of the 12 samples
    perm = donor_permutation(scenes, seed=0)
    assert sorted(perm.tolist()) == list(range(12))  # a permutation: every sample donates once
    assert all(scenes[k] != scenes[d] for k, d in enumerate(perm))
    assert np.array_equal(perm, donor_permutation(scenes, seed=0)) and not np.array_equal(perm, donor_permutation(scenes, seed=1))
    one = donor_permutation(["a"] * 4, seed=0)  # one scene: other samples of it, none its own donor
    assert sorted(one.tolist()) == [0, 1, 2, 3] and all(one != np.arange(4))


def test_camera_reliance_plans_each_sample_with_another_samples_and_with_blank_images(train_infos, infos, tmp_path):
    import json

    from echop.checkpoint import load_model
    from echop.data.dataset import PlanningDataset, collate
    from echop.evaluate import evaluate
    from echop.metrics import score

    run = train(_cfg(train_infos, tmp_path / "c", "max_steps=2"), log=lambda *_: None)
    val, out = str(infos[2]["val"]), tmp_path / "ev"
    m = evaluate(run["last_checkpoint"], val, str(out), log=lambda *_: None)
    assert json.loads((out / "metrics.json").read_text())["camera"] == m["camera"]
    c = m["camera"]
    with np.load(out / "camera_plans.npz") as f, np.load(out / "predictions.npz") as p:
        plans, arrays = {k: f[k] for k in f.files}, {k: p[k] for k in p.files}
    np.testing.assert_array_equal(plans["own"], arrays["pred_traj"])
    for variant in ("own", "other", "blank"):  # each L2 is the metric of that variant's plans
        assert c[variant]["l2_avg_uniad"] == pytest.approx(score(dict(arrays, pred_traj=plans[variant]))["uniad"]["L2"]["avg"])
    assert c["reliance"] == pytest.approx(c["other"]["l2_avg_uniad"] / c["own"]["l2_avg_uniad"])
    assert not np.allclose(plans["other"], plans["own"], atol=1e-3) and not np.allclose(plans["blank"], plans["own"], atol=1e-3)
    # Sample k planned with donor d's whole image queue (its own can_bus, command, calibration), and with zeros.
    donors = plans["donors"]
    model, cfg = load_model(run["last_checkpoint"])
    val_infos = infos[1]
    ds = PlanningDataset(val_infos, cfg.data, train=False, seed=cfg.seed)
    with torch.no_grad():
        for k in (0, len(val_infos) // 2, len(val_infos) - 1):
            batch, donor = collate([ds[k]]), collate([ds[int(donors[k])]])
            assert int(donors[k]) != k
            other = model(dict(batch, img=donor["img"]))["traj"][0].cumsum(0).numpy()
            blank = model(dict(batch, img=torch.zeros_like(batch["img"])))["traj"][0].cumsum(0).numpy()
            np.testing.assert_allclose(plans["other"][k], other, atol=1e-5)
            np.testing.assert_allclose(plans["blank"][k], blank, atol=1e-5)


class _RunsACommand:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):  # what a crafted checkpoint does: call a function while loading
        import shutil

        return (shutil.copyfile, (__file__, self.marker))


def test_a_checkpoint_that_would_run_code_is_refused_and_an_old_one_still_resumes(train_infos, infos, tmp_path, capsys):
    run = train(_cfg(train_infos, tmp_path / "r", "max_steps=1"), log=lambda *_: None)
    state = torch.load(run["last_checkpoint"], weights_only=True)
    marker, evil = tmp_path / "it_ran", tmp_path / "evil.pt"
    torch.save({**state, "ema": _RunsACommand(marker)}, evil)
    assert cli.main(["eval", "--checkpoint", str(evil), "--infos", str(infos[2]["val"]), "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert "evil.pt" in err and "was not loaded" in err and "Traceback" not in err
    assert not marker.exists() and not (tmp_path / "e").exists()
    # A checkpoint of an earlier echop holds numpy's RNG state as numpy's own tuple (a numeric array): it
    # loads safely and resumes exactly as today's layout does.
    n = state["rng"]["numpy"]
    old = tmp_path / "old.pt"
    torch.save({**state, "rng": {**state["rng"], "numpy": ("MT19937", n["key"].numpy().astype(np.uint32), n["pos"],
                                                             n["has_gauss"], n["gauss"])}}, old)
    a = train(_cfg(train_infos, tmp_path / "a", "max_steps=3"), resume=str(old), log=lambda *_: None)
    b = train(_cfg(train_infos, tmp_path / "b", "max_steps=3"), resume=run["last_checkpoint"], log=lambda *_: None)
    assert [h["total"] for h in a["losses"]] == [h["total"] for h in b["losses"]] and len(a["losses"]) == 2


def test_bev_spread_is_zero_for_a_collapsed_bev_and_one_for_opposite_bevs():
    from echop.evaluate import bev_spread

    a = torch.randn(5, 4, dtype=torch.float64)
    assert bev_spread(3 * a, 3 * a**2, 3) == pytest.approx(0.0, abs=1e-6)  # three identical BEVs
    ones = torch.ones(5, 4, dtype=torch.float64)
    assert bev_spread(0 * ones, 2 * ones, 2) == pytest.approx(1.0)  # +1 and -1 everywhere: all sample-specific


def test_ego_mlp_baseline_trains_with_the_same_engine(train_infos, infos, tmp_path, capsys):
    cfg = _cfg(train_infos, tmp_path / "mlp", "planner=ego_mlp", "max_steps=20", "optim.lr=1e-3", "optim.warmup_iters=1")
    run = train(cfg, log=lambda *_: None)
    losses = [h["traj"] for h in run["losses"]]
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])  # it learns: 0.48 -> 0.19 m when written
    assert cli.main(["eval", "--checkpoint", run["last_checkpoint"], "--infos", str(infos[2]["val"]),
                     "--out", str(tmp_path / "mlp_eval")]) == 0
    assert "| ego-status MLP |" in capsys.readouterr().out


def test_ablation_runner_writes_one_table(train_infos, infos, tmp_path):
    from echop.ablate import ablate

    res = ablate("tiny", str(tmp_path / "abl"), [f"train_infos={train_infos}", f"val_infos={infos[2]['val']}", "max_steps=1"],
                 only=["EchoP (CFC)", "SSR (no CFC, λ_futbev=1.0)"], log=lambda *_: None)
    table = (tmp_path / "abl" / "ablations.md").read_text()
    assert "| EchoP (CFC) |" in table and "| SSR (no CFC, λ_futbev=1.0) |" in table
    assert set(res) == {"EchoP (CFC)", "SSR (no CFC, λ_futbev=1.0)"}


def test_override_types_are_coerced():
    cfg = load("tiny", None, ["optim.lr=1e-3", "max_steps=5", "model.cfc=false", "data.image_size=[320, 180]",
                              "model.image_size=[320, 180]"])
    assert cfg.optim.lr == 1e-3 and isinstance(cfg.optim.lr, float) and cfg.data.image_size == (320, 180)
    with pytest.raises(KeyError, match="expects a bool"):
        load("tiny", None, ["model.cfc=maybe"])


def test_sigkill_mid_epoch_then_resume_is_exact(train_infos, tmp_path):
    """kill -9 (no Ctrl-C handler runs): the last checkpoint on disk resumes to the same weights as a run that
    was never interrupted."""
    args = [f"train_infos={train_infos}", "data.photometric=true", "max_steps=6", "save_every=1", "keep_last=2"]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in the subprocess: the same float summation order
    try:
        _sigkill_and_resume(args, tmp_path)
    finally:
        torch.set_num_threads(threads)


def _sigkill_and_resume(args, tmp_path):
    import signal
    import time

    straight = train(load("tiny", None, [*args, f"run_dir={tmp_path / 'straight'}"]), log=lambda *_: None)
    run = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "echop.cli", "train", "--preset", "tiny", *args, f"run_dir={run}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=dict(os.environ, OMP_NUM_THREADS="1"))
    deadline = time.time() + 240
    while not (run / "checkpoints" / "step_0000003.pt").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL  # killed, not finished
    last = sorted((run / "checkpoints").glob("step_*.pt"))[-1]
    assert 3 <= load_checkpoint(last)["step"] < 6
    resumed = train(load("tiny", None, [*args, f"run_dir={run}"]), resume=str(last), log=lambda *_: None)
    a, b = load_checkpoint(straight["last_checkpoint"]), load_checkpoint(resumed["last_checkpoint"])
    assert a["step"] == b["step"] == 6
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k


def test_a_checkpoint_write_killed_midway_leaves_the_previous_one_loadable(train_infos, tmp_path):
    """The process dies (SIGKILL) while writing its second checkpoint: half a file is on disk, under a temporary
    name; the first checkpoint still loads and resumes, and nothing mistakes the fragment for a checkpoint."""
    run = tmp_path / "r"
    script = (
        "import os, signal, torch\n"
        "calls, real_save = [], torch.save\n"
        "def save(obj, f):\n"
        "    calls.append(f)\n"
        "    if len(calls) == 2:\n"
        "        open(f, 'wb').write(b'half a checkpoint')\n"
        "        os.kill(os.getpid(), signal.SIGKILL)\n"
        "    real_save(obj, f)\n"
        "torch.save = save\n"
        "from echop import cli\n"
        f"cli.main(['train', '--preset', 'tiny', 'train_infos={train_infos}', 'run_dir={run}', 'max_steps=3', 'save_every=1'])\n")
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert res.returncode == -9, res.stderr[-2000:]
    files = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert files[0].startswith(".step_0000002.pt.tmp-") and files[1:] == ["step_0000001.pt"], files
    assert load_checkpoint(run / "checkpoints" / "step_0000001.pt")["step"] == 1
    resumed = train(_cfg(train_infos, run, "max_steps=3"), resume=str(run / "checkpoints" / "step_0000001.pt"),
                    log=lambda *_: None)
    assert resumed["steps"] == 3 and load_checkpoint(resumed["last_checkpoint"])["step"] == 3
