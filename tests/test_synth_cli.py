"""``echop synth``: determinism and bad arguments (clear message, non-zero exit, nothing touched)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from echop import cli
from echop.synth import generate as gen
from echop.synth.generate import SynthConfig, generate

SMALL = dict(scenes=2, seed=11, keyframes=4, width=160, height=90)


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "echop_synth.json"}


def test_same_seed_gives_identical_bytes_whatever_the_workers(tmp_path):
    a = generate(SynthConfig(out=str(tmp_path / "a"), workers=1, **SMALL))
    b = generate(SynthConfig(out=str(tmp_path / "b"), workers=2, **SMALL))
    da, db = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert da == db
    assert any(k.endswith(".jpg") for k in da) and any(k.endswith("sample_annotation.json") for k in da)
    assert a["scenes"] == b["scenes"] and a["split"] == b["split"]
    c = generate(SynthConfig(out=str(tmp_path / "c"), workers=1, **(SMALL | {"seed": 12})))
    assert _digest(tmp_path / "c") != da and c["scenes"] != a["scenes"]


def _run(capsys, *args) -> tuple[int, str]:
    code = cli.main(["synth", *args])
    return code, capsys.readouterr().err


def test_bad_arguments(tmp_path, capsys):
    out = tmp_path / "out"
    code, err = _run(capsys, "--out", str(out), "--scenes", "0")
    assert code == 2 and "--scenes must be at least 1" in err and not out.exists()
    code, err = _run(capsys, "--out", str(out), "--scenes", "1", "--families", "intersection,parkinglot")
    assert code == 2 and "unknown scenario family parkinglot" in err and not out.exists()
    code, err = _run(capsys, "--out", str(out), "--scenes", "1", "--recovery-every", "1")
    assert code == 2 and "--recovery-every must be 0" in err and not out.exists()
    code, err = _run(capsys, "--out", str(out), "--scenes", "1", "--signals", "1.5")
    assert code == 2 and "--signals must be a share between 0 and 1" in err and not out.exists()
    code, err = _run(capsys, "--out", "/proc/echop-synth-test", "--scenes", "1")
    assert code == 2 and "cannot write in /proc" in err
    a_file = tmp_path / "file"
    a_file.write_text("x")
    code, err = _run(capsys, "--out", str(a_file / "sub"), "--scenes", "1")
    assert code == 2 and "is a file" in err
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    code, err = _run(capsys, "--out", str(out), "--scenes", "1")
    assert code == 2 and "not empty; pass --overwrite" in err
    assert [p.name for p in out.iterdir()] == ["keep.txt"] and (out / "keep.txt").read_text() == "precious"


def test_failed_generation_keeps_the_old_dataset(tmp_path, monkeypatch):
    out = tmp_path / "data"
    generate(SynthConfig(out=str(out), workers=1, **(SMALL | {"scenes": 1})))
    before = _digest(out)

    def boom(job):
        raise RuntimeError("simulated failure")

    monkeypatch.setattr(gen, "_run_scene", boom)
    with pytest.raises(RuntimeError):
        generate(SynthConfig(out=str(out), workers=1, overwrite=True, **(SMALL | {"scenes": 1})))
    assert _digest(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]  # no partial directory left behind
    assert json.loads((out / "echop_synth.json").read_text())["config"]["scenes"] == 1
