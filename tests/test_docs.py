"""The README and docs/ link only to files and headings that exist, and quote only echop commands, flags and
config keys that exist."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import re
import shlex
from pathlib import Path

import pytest

from echop import config
from echop.ablate import ABLATIONS
from echop.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def anchors(page: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    heads = re.findall(r"^#+ (.+)$", re.sub(r"```.*?```", "", page.read_text(), flags=re.S), flags=re.M)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in heads}


def broken(page: Path) -> list[str]:
    out = []
    for target in LINK.findall(page.read_text()):
        if re.match(r"[a-z]+://", target):
            continue
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.exists():
            out.append(f"{page.name}: {target} (no such file)")
        elif anchor and file.suffix == ".md" and anchor not in anchors(file):
            out.append(f"{page.name}: {target} (no such heading)")
    return out


def test_every_relative_link_and_heading_anchor_exists():
    assert len(PAGES) > 5
    assert [b for page in PAGES for b in broken(page)] == []


def test_a_broken_link_is_found(tmp_path):
    page = tmp_path / "page.md"
    (tmp_path / "other.md").write_text("# A heading\n")
    page.write_text("[ok](other.md#a-heading) [gone](missing.md) [bad](other.md#nowhere)\n")
    assert broken(page) == ["page.md: missing.md (no such file)", "page.md: other.md#nowhere (no such heading)"]


# --- commands and config keys quoted in the pages ------------------------------------------------------------

FENCE = re.compile(r"```[^\n]*\n(.*?)```", re.S)
INLINE = re.compile(r"`([^`\n]+)`")
CONFIG_KEY = re.compile(r"(?:model|data|optim)\.[a-z_.]*[a-z_](?:=\S+)?")
SHELL_END = {"|", "||", "&&", ";", ">", ">>", "2>&1", "&"}


def echop_argv(tokens: list[str]) -> list[str] | None:
    """The arguments after ``echop`` (``.venv/bin/echop``, ``python -m echop.cli``, ``torchrun ... -m echop.cli``),
    up to the end of the shell command; None when ``tokens`` do not run echop."""
    for i, tok in enumerate(tokens):
        if tok == "echop" or tok.endswith("/echop") or (tok == "echop.cli" and i and tokens[i - 1] == "-m"):
            rest = tokens[i + 1:]
            end = next((j for j, t in enumerate(rest) if t in SHELL_END), len(rest))
            return rest[:end]
    return None


def quoted_commands(page: Path) -> tuple[list[list[str]], list[list[str]]]:
    """(commands in code blocks, commands in inline code) of ``page``, as argument lists after ``echop``."""
    text = page.read_text()
    blocks = []
    for block in FENCE.findall(text):
        for line in block.replace("\\\n", " ").splitlines():
            try:
                argv = echop_argv(shlex.split(line, comments=True))
            except ValueError:  # not shell (an unbalanced quote in Python or prose)
                continue
            if argv:
                blocks.append(argv)
    inline = [argv for span in INLINE.findall(FENCE.sub("", text))
              if span.startswith(("echop ", ".venv/bin/echop ")) and (argv := echop_argv(span.split()))]
    return blocks, inline


def subparsers() -> dict[str, argparse.ArgumentParser]:
    (action,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return action.choices


def config_problem(item: str) -> str | None:
    """Why the dotted config override or key ``item`` (``model.cfc=false``, ``data.image_cache``) is wrong, or None."""
    key, has_value, value = item.partition("=")
    try:
        if has_value and not value.startswith(("$", ".", "<")) and value not in ("N", "K"):
            config.apply(config.TrainConfig(), config.parse_overrides([item]))
        else:
            config.get(config.TrainConfig(), key)
    except (AttributeError, config.ConfigError) as e:
        return f"{item} ({e})" if str(e) else item
    return None


def command_problems(page: Path) -> list[str]:
    """Every quoted ``echop`` command whose subcommand or flags do not exist, every code-block command that does
    not parse, and every quoted config key that is not a field of the config."""
    subs, out = subparsers(), []
    blocks, inline = quoted_commands(page)
    for argv in blocks + inline:
        cmd = " ".join(argv)
        if not argv or argv[0] not in subs:
            out.append(f"{page.name}: echop {cmd} (no such subcommand)")
            continue
        known = subs[argv[0]]._option_string_actions
        flags = [t.strip("[]").split("=")[0] for t in argv[1:] if t.strip("[]").startswith("--")]
        out += [f"{page.name}: echop {cmd} ({f} is not a flag of echop {argv[0]})" for f in flags if f not in known]
        overrides = [t for t in argv[1:] if CONFIG_KEY.fullmatch(t)
                     or (argv[0] in ("train", "ablate") and re.fullmatch(r"[a-z_][\w.]*=\S*", t))]
        out += [f"{page.name}: echop {cmd}: {p}" for t in overrides if (p := config_problem(t))]
        if argv[0] == "ablate" and "--only" in argv[:-1]:
            only = argv[argv.index("--only") + 1].split(";")
            out += [f"{page.name}: echop {cmd}: no ablation named {n!r}" for n in only if n not in ABLATIONS]
    for argv in blocks:
        if argv[0] in subs:
            err = io.StringIO()
            try:
                with contextlib.redirect_stderr(err):
                    build_parser().parse_args(argv)
            except SystemExit:
                out.append(f"{page.name}: echop {' '.join(argv)} does not parse ({err.getvalue().strip().splitlines()[-1]})")
    for span in INLINE.findall(FENCE.sub("", page.read_text())):
        if not span.startswith(("echop ", ".venv/bin/echop ")):
            out += [f"{page.name}: `{span}`: {p}" for t in span.split() if CONFIG_KEY.fullmatch(t)
                    and (p := config_problem(t))]
    return sorted(set(out), key=out.index)


def test_every_quoted_echop_command_and_config_key_exists():
    commands = [c for page in PAGES for part in quoted_commands(page) for c in part]
    assert len(commands) > 30 and {c[0] for c in commands} >= {"synth", "prepare", "train", "eval", "drive", "export"}
    assert [p for page in PAGES for p in command_problems(page)] == []


def test_a_stale_command_is_found(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("Run `echop trian` or `echop eval --no-such-flag X`, with `model.no_such_key=1`.\n\n```bash\n"
                    ".venv/bin/echop train --preset tiny model.cfc=maybe \\\n  run_dri=runs/x\n"
                    "echop drive --routes\necho x | .venv/bin/echop ablate --only 'N_s=8;N_s=4' # and a comment\n```\n")
    assert command_problems(page) == [
        "page.md: echop train --preset tiny model.cfc=maybe run_dri=runs/x: model.cfc=maybe "
        "(config key 'model.cfc' expects a bool, got 'maybe')",
        "page.md: echop train --preset tiny model.cfc=maybe run_dri=runs/x: run_dri=runs/x (unknown config key "
        f"'run_dri'; valid keys here: {', '.join(sorted(f.name for f in dataclasses.fields(config.TrainConfig)))})",
        "page.md: echop ablate --only N_s=8;N_s=4: no ablation named 'N_s=4'",
        "page.md: echop trian (no such subcommand)",
        "page.md: echop eval --no-such-flag X (--no-such-flag is not a flag of echop eval)",
        "page.md: echop drive --routes does not parse (echop drive: error: argument --routes: expected one argument)",
        "page.md: `model.no_such_key=1`: model.no_such_key=1 (unknown config key 'model.no_such_key'; valid keys here: "
        + ", ".join(sorted(f.name for f in dataclasses.fields(config.ModelConfig))) + ")",
    ]


# --- the performance page's tables come from the benchmark's JSON -----------------------------------------

def bench_result(forward_s: float = 1.7) -> dict:
    """A ``bench_model --out`` result with every part perf_page reads (numbers made up for the test)."""
    from benchmarks.perf_page import STAGES, VARIANTS

    stage = {v: 0.4 for v in VARIANTS} | {f"speedup_{v}": 1.5 for v in VARIANTS[1:]} | {"machine_sgemm_gmac_s": 80.0}
    ev = {k: dict(stage) for k in STAGES} | {"max_abs_traj_diff_m": {v: 1e-7 for v in VARIANTS[1:]}}
    ev["forward_s"]["fast"] = forward_s
    grads = ("out", "grad_value", "grad_loc", "grad_weights")
    kernel = {"forward_speedup": 6.0, "fwd_bwd_speedup": 4.0, "max_abs_diff": dict.fromkeys(grads, 1e-6),
              "max_abs_of_reference": dict.fromkeys(grads, 25.0)}
    conv = {"preset": "paper", "channels": 256, "map": [24, 40], "direct_s": 0.03, "winograd_s": 0.02,
            "winograd_speedup": 1.5, "max_abs_diff_from_float64": {"winograd": 3e-5}, "max_abs_of_output": 3.0}
    train = {f"cfc_{c}_{i}_s": 0.2 for c in ("on", "off") for i in ("reference", "gather")} | {"cfc_on_over_off": 1.05}
    timed = {"s": 1.0, "minor_faults": 10, "system_s": 0.0}
    return {"host": {"cpu": "Test CPU", "cores": 2, "torch": "2.x", "date": "2026-01-01"},
            "command": "python -m benchmarks.bench_model", "kernels": {"tsa": kernel, "sca": kernel, "winograd": [conv]},
            "eval_forward": {"paper": ev, "tiny": ev}, "train_step": {"tiny": train, "paper": train},
            "malloc": {"paper": {"eval_forward": {"kept": timed, "glibc_default": timed, "kept_speedup": 1.0}}}}


def bf16_result() -> dict:
    runs = {a: {"eval_s": s, "l2_avg_uniad": 1.2, "l2_avg_vad": 0.7, "cr_avg_uniad": 0.65, "L_curbev": 0.02,
                "num_samples": 102} for a, s in (("none", 20.0), ("bf16", 30.0))}
    model = runs | {"plans_moved_mean_m": 0.01, "plans_moved_max_m": 0.05, "slowdown": 1.5}
    return {"host": {"cpu": "Test CPU", "cores": 2, "torch": "2.x", "date": "2026-01-01", "avx512_bf16": True, "amx": False},
            "command": "python -m benchmarks.bench_bf16", "run": "runs/demo", "models": {"EchoP": model, "SSR": model}}


def all_results() -> dict:
    """Every benchmark's result, as perf_page reads them (numbers made up for the test)."""
    meta = {"host": {"cpu": "Test CPU", "cores": 2, "torch": "2.x", "date": "2026-01-01"}, "command": "python -m …"}
    loader = meta | {"results": [{"source": "640x360", "preset": "tiny", "size": "160x90", "workers": w,
                                  "samples_per_s": 50.0 + w} for w in (0, 2)]}
    synth = meta | {"generation": {"scenes": 24, "keyframes": 960, "image_size": "640x360", "workers": 2, "seconds": 80.0,
                                   "keyframes_per_s": 12.0},
                    "dataset": {"mb_per_keyframe": 0.28, "rejected_expert_attempts": 1,
                                "commands": {"right": 0.14, "left": 0.13, "straight": 0.73, "keyframes": 936}},
                    "expert": {"all": {"scenes": 50, "collision_rate": 0.0, "offroad_scene_rate": 0.0, "route_completion": 0.9}}}
    train = meta | {"train_1proc": {"steps": 20, "samples_per_s": 4.4}, "eval": {"samples": 20, "samples_per_s": 3.0},
                    "train_ddp_2proc_gloo": {"samples_per_s": 1.4}}
    return {"model": bench_result(), "bf16": bf16_result(), "loader": loader, "synth": synth, "train": train}


def test_the_performance_page_is_written_from_the_benchmarks_json(tmp_path):
    from benchmarks.perf_page import BLOCK, TABLES, main, render

    page = (ROOT / "docs" / "performance.md").read_text() + (ROOT / "README.md").read_text()
    assert sorted(m.group(2) for m in BLOCK.finditer(page)) == sorted(TABLES)  # every table has its place, once
    once, kept = render(page, all_results())
    assert kept == [] and render(once, all_results()) == (once, [])
    assert "| eval forward, median | 0.400 s | 0.400 s | 1.70 s |" in once and "20.0 / 20.0 s | 30.0 / 30.0 s" in once
    assert "| 640x360 | 160x90 (tiny) | 50.0 samples/s | 52.0 samples/s |" in once and "80 s (12.0 keyframes/s)" in once
    assert BLOCK.sub("", once) == BLOCK.sub("", page)  # the prose around the tables is left alone
    assert "| eval forward ≤ 2.2 s (fast, median) | 1.70 s | met |" in once
    assert "| eval forward ≤ 2.2 s (fast, median) | 2.40 s | **missed** |" in render(page, {"model": bench_result(2.4)})[0]
    assert sorted(render(once, {"model": bench_result()})[1]) == ["bf16", "loader", "synth", "train"]  # kept as they were
    # A run without the paper preset fills nothing and names what it lacks.
    partial = bench_result()
    del partial["eval_forward"]["paper"], partial["malloc"]["paper"]
    with pytest.raises(ValueError, match="paper-inference .*'paper'"):
        render(page, {"model": partial})
    doc, results = tmp_path / "performance.md", tmp_path / "bench"
    doc.write_text(page)
    results.mkdir()
    args = ["--results", str(results), "--page", str(doc)]
    assert main(args) == 2  # no results at all
    (results / "model.json").write_text(json.dumps(partial))
    assert main(args) == 2 and doc.read_text() == page
    (results / "model.json").write_text("{not json")
    assert main(args) == 2 and doc.read_text() == page
    (results / "model.json").write_text(json.dumps(bench_result()))
    assert main([*args, "--page", str(tmp_path / "missing.md")]) == 2 and doc.read_text() == page
    assert main(args) == 0 and "1.70 s | met" in doc.read_text() and "takes 1.70 s against the reference's 0.400 s" in doc.read_text()
