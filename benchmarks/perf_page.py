"""docs/performance.md's tables, written from the JSON that each benchmark saves (``benchmarks.results``):
``runs/bench/{model,bf16,loader,synth,train}.json`` from ``bench_model``, ``bench_bf16``, ``bench_loader``,
``bench_synth`` and ``bench_train``.

    python -m benchmarks.perf_page [--results runs/bench] [--page docs/performance.md --page README.md]

Each table sits between ``<!-- perf:NAME -->`` and ``<!-- /perf:NAME -->`` in the page and is replaced
whole; the prose around it is left alone. The tables of a benchmark whose JSON file does not exist are
left as they are (and named); a table whose numbers are not in its JSON (a run without the paper preset,
say) is an error that names it, and the page is then left as it was.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

STAGES = {"backbone_s": "backbone", "bev_encoder_s": "BEV encoder, no previous BEV",
          "bev_encoder_with_prev_bev_s": "BEV encoder with a previous BEV", "head_s": "head (scene tokens + decoder)",
          "forward_s": "eval forward, median"}
VARIANTS = ("reference", "direct", "fast", "compiled")
TARGETS = {"tsa_speedup": 3.0, "sca_speedup": 3.0, "encoder_s": 0.5, "eval_forward_s": 2.2}


def _s(v: float) -> str:
    return f"{v:.3f} s" if v < 1 else f"{v:.2f} s"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def source(r: dict) -> str:
    h = r["host"]
    return f"`{r['command']}`, {h['date']}, {h['cpu']} ({h['cores']} cores), torch {h['torch']}"


def inference(r: dict, preset: str) -> str:
    e = r["eval_forward"][preset]
    rows = [[name, *(_s(e[k][v]) for v in VARIANTS)] for k, name in STAGES.items()]
    rows.append(["eval forward, speed-up over the reference (median of same-round ratios)", "",
                 *(f"×{e['forward_s'][f'speedup_{v}']:.2f}" for v in VARIANTS[1:])])
    rows.append(["max plan difference from the reference", "",
                 *(f"{e['max_abs_traj_diff_m'][v]:.1e} m" for v in VARIANTS[1:])])
    gmac = [e[k]["machine_sgemm_gmac_s"] for k in STAGES]
    return (_table([f"{preset} preset", *VARIANTS], rows)
            + f"\n\nsgemm at {min(gmac):.0f}–{max(gmac):.0f} GMAC/s; {source(r)}.")


def attention_speed(r: dict) -> str:
    k = r["kernels"]
    return _table(["paper shapes", "forward", "forward + backward"],
                  [[label, f"×{k[n]['forward_speedup']:.2f}", f"×{k[n]['fwd_bwd_speedup']:.2f}"]
                   for n, label in (("tsa", "TSA (10 000 queries, 2 queue frames of 100×100, 8 heads × 4 points)"),
                                    ("sca", "SCA (6 cameras × 2 500 queries, 12×20 maps, 8 heads × 8 points)"))])


def attention_agreement(r: dict) -> str:
    def cell(n: str, key: str, scaled: bool) -> str:
        d = r["kernels"][n]["max_abs_diff"][key]
        return f"{d:.1e} of {r['kernels'][n]['max_abs_of_reference'][key]:,.0f}".replace(",", " ") if scaled else f"{d:.1e}"
    return _table(["", "outputs", "value gradients", "location gradients", "weight gradients"],
                  [[n.upper(), cell(n, "out", False), cell(n, "grad_value", False), cell(n, "grad_loc", True),
                    cell(n, "grad_weights", True)] for n in ("tsa", "sca")])


def targets(r: dict) -> str:
    k, e = r["kernels"], r["eval_forward"]["paper"]
    fast = lambda stage: e[stage]["fast"]  # noqa: E731
    ok = lambda good: "met" if good else "**missed**"  # noqa: E731
    rows = [[f"{n.upper()} ≥ ×{TARGETS[n + '_speedup']:.0f}, forward and forward + backward",
             f"×{k[n]['forward_speedup']:.2f}, ×{k[n]['fwd_bwd_speedup']:.2f}",
             ok(min(k[n]["forward_speedup"], k[n]["fwd_bwd_speedup"]) >= TARGETS[n + "_speedup"])] for n in ("tsa", "sca")]
    rows.append([f"encoder ≤ {TARGETS['encoder_s']} s (fast)", f"{_s(fast('bev_encoder_s'))} without a previous BEV, "
                 f"{_s(fast('bev_encoder_with_prev_bev_s'))} with one",
                 ok(max(fast("bev_encoder_s"), fast("bev_encoder_with_prev_bev_s")) <= TARGETS["encoder_s"])])
    rows.append([f"eval forward ≤ {TARGETS['eval_forward_s']} s (fast, median)", _s(fast("forward_s")),
                 ok(fast("forward_s") <= TARGETS["eval_forward_s"])])
    return _table(["target", "in this run", ""], rows)


def winograd(r: dict) -> str:
    return _table(["preset", "channels", "map (6 cameras)", "direct", "Winograd", "speed-up", "max error vs float64"],
                  [[c["preset"], str(c["channels"]), "×".join(map(str, c["map"])), f"{c['direct_s'] * 1e3:.1f} ms",
                    f"{c['winograd_s'] * 1e3:.1f} ms", f"×{c['winograd_speedup']:.2f}",
                    f"{c['max_abs_diff_from_float64']['winograd']:.1e} of {c['max_abs_of_output']:.0f}"]
                   for c in r["kernels"]["winograd"]])


def training(r: dict) -> str:
    t = r["train_step"]
    presets = [p for p in ("tiny", "paper") if p in t]
    if not presets:
        raise KeyError("train_step")
    rows = [[f"cfc {c}: reference → gather attention",
             *(f"{_s(t[p][f'cfc_{c}_reference_s'])} → {_s(t[p][f'cfc_{c}_gather_s'])}" for p in presets)]
            for c in ("off", "on")]
    rows.append(["cost of the echo pass (cfc on / off, gather)", *(f"×{t[p]['cfc_on_over_off']:.2f}" for p in presets)])
    return _table(["training step", *presets], rows) + f"\n\n{source(r)}."


def bf16(r: dict) -> str:
    m = r["models"]
    rows = [[f"{name}, L2 avg UniAD / VAD", *(f"{x[a]['l2_avg_uniad']:.4f} / {x[a]['l2_avg_vad']:.4f} m" for a in ("none", "bf16")),
             f"{x['plans_moved_mean_m']:.3f} / {x['plans_moved_max_m']:.3f} m"] for name, x in m.items()]
    rows += [[f"{name}, CR avg UniAD; L_curbev", *(f"{x[a]['cr_avg_uniad']:.2f} %; {x[a]['L_curbev']:.4f}" for a in ("none", "bf16")), ""]
             for name, x in m.items()]
    rows.append([f"eval time ({' / '.join(m)})", " / ".join(f"{x['none']['eval_s']:.1f}" for x in m.values()) + " s",
                 " / ".join(f"{x['bf16']['eval_s']:.1f}" for x in m.values()) + " s ("
                 + " / ".join(f"×{x['slowdown']:.2f}" for x in m.values()) + ")", ""])
    n = next(iter(m.values()))["none"]["num_samples"]
    return (_table(["checkpoint", "fp32", "bf16 autocast", "plans moved, mean / max"], rows)
            + f"\n\n{n} val samples of `{r['run']}`; {source(r)}; AVX-512 BF16: {r['host']['avx512_bf16']}, "
              f"AMX: {r['host']['amx']}.")


def malloc(r: dict) -> str:
    def cell(m: dict) -> str:
        faults = f"{m['minor_faults']:,.0f}".replace(",", " ")
        return f"{_s(m['s'])}, {faults} page faults, {m['system_s']:.2f} s system"
    rows = [[f"{p}: {'eval forward (fast)' if task == 'eval_forward' else 'training step (cfc on, gather)'}",
             cell(m["glibc_default"]), cell(m["kept"]), f"×{m['kept_speedup']:.2f}"]
            for p, tasks in r["malloc"].items() for task, m in tasks.items()]
    if not rows:
        raise KeyError("malloc")
    return _table(["", "glibc's defaults", "freed memory kept", "ratio"], rows)


def loader(r: dict) -> str:
    rows: dict[tuple[str, str], dict[int, float]] = {}
    for x in r["results"]:
        rows.setdefault((x["source"], f"{x['size']} ({x['preset']})"), {})[x["workers"]] = x["samples_per_s"]
    workers = sorted({w for v in rows.values() for w in v})
    return (_table(["JPEG source", "output size", *(f"{w} workers" for w in workers)],
                   [[src, size, *(f"{v[w]:.1f} samples/s" for w in workers)] for (src, size), v in rows.items()])
            + f"\n\n{source(r)}.")


def synth(r: dict) -> str:
    g, d, e = r["generation"], r["dataset"], r["expert"]["all"]
    c = d["commands"]
    return _table(["measurement", "value"], [
        [f"generation, {g['scenes']} scenes × {g['keyframes'] // g['scenes']} keyframes, 6 cameras at {g['image_size']}, "
         f"{g['workers']} workers", f"{g['seconds']:.0f} s ({g['keyframes_per_s']:.1f} keyframes/s)"],
        ["size on disk", f"{d['mb_per_keyframe']:.2f} MB per keyframe"],
        [f"commands over those {c['keyframes']} keyframes with a future",
         f"right {100 * c['right']:.1f} %, left {100 * c['left']:.1f} %, straight {100 * c['straight']:.1f} %"],
        [f"expert over {e['scenes']} scenes (first attempts): collisions / off-road scenes / route completion",
         f"{100 * e['collision_rate']:.0f} % / {100 * e['offroad_scene_rate']:.0f} % / {100 * e['route_completion']:.0f} %"],
        [f"expert re-simulations needed while generating those {g['scenes']} scenes", str(d["rejected_expert_attempts"])],
    ]) + f"\n\n{source(r)}."


def train_throughput(r: dict) -> str:
    return _table(["tiny preset, batch 1 per process", "samples/s"], [
        [f"training, 1 process ({r['train_1proc']['steps']} steps)", f"{r['train_1proc']['samples_per_s']:.2f}"],
        [f"evaluation ({r['eval']['samples']} samples, the camera diagnostic's three passes included)",
         f"{r['eval']['samples_per_s']:.2f}"],
        ["training, DDP with 2 gloo processes, process start-up included", f"{r['train_ddp_2proc_gloo']['samples_per_s']:.2f}"],
    ]) + f"\n\n{source(r)}."


def speed_summary(r: dict) -> str:
    """The README's lines on speed."""
    k, e = r["kernels"], r["eval_forward"]["paper"]["forward_s"]
    return (f"* At the paper preset, the gather deformable attention is faster than mmcv's `grid_sample` formulation:\n"
            f"  ×{k['tsa']['forward_speedup']:.2f} forward and ×{k['tsa']['fwd_bwd_speedup']:.2f} forward + backward for TSA, "
            f"×{k['sca']['forward_speedup']:.2f} and ×{k['sca']['fwd_bwd_speedup']:.2f} for SCA, within "
            f"{max(k[n]['max_abs_diff']['out'] for n in ('tsa', 'sca')):.1e} of it.\n"
            f"* The eval forward takes {_s(e['fast'])} against the reference's {_s(e['reference'])} "
            f"(×{e['speedup_fast']:.2f}, median of same-round ratios).\n"
            f"* Measured by `{r['command']}` on {r['host']['date']} ({r['host']['cpu']}, {r['host']['cores']} cores).")


TABLES = {"paper-inference": ("model", lambda r: inference(r, "paper")), "tiny-inference": ("model", lambda r: inference(r, "tiny")),
          "attention-speed": ("model", attention_speed), "attention-agreement": ("model", attention_agreement),
          "targets": ("model", targets), "winograd": ("model", winograd), "training": ("model", training),
          "malloc": ("model", malloc), "bf16": ("bf16", bf16), "loader": ("loader", loader), "synth": ("synth", synth),
          "train": ("train", train_throughput), "speed-summary": ("model", speed_summary)}
BLOCK = re.compile(r"(<!-- perf:([\w-]+) -->\n).*?(\n<!-- /perf:\2 -->)", re.S)


def render(page: str, results: dict[str, dict]) -> tuple[str, list[str]]:
    """``page`` with every perf block of the benchmarks in ``results`` ({"model": ..., "bf16": ...}) rewritten,
    and the names of the blocks left as they were (their benchmark's result not given). A ValueError names
    the blocks that cannot be filled."""
    missing, unknown, kept = [], [], []

    def fill(m: re.Match) -> str:
        name = m.group(2)
        if name not in TABLES:
            unknown.append(name)
            return m.group(0)
        bench, table = TABLES[name]
        if bench not in results:
            kept.append(name)
            return m.group(0)
        try:
            return m.group(1) + table(results[bench]) + m.group(3)
        except KeyError as e:
            missing.append(f"{name} (no {e.args[0]!r} in the {bench} benchmark's JSON)")
            return m.group(0)
    out = BLOCK.sub(fill, page)
    if unknown or missing:
        raise ValueError("; ".join([*(f"unknown table {n!r}; known: {', '.join(TABLES)}" for n in unknown), *missing]))
    return out, kept


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", default="runs/bench", help="folder of the benchmarks' <name>.json files")
    ap.add_argument("--page", action="append", help="a page holding perf blocks; repeatable "
                    "(default: docs/performance.md and README.md)")
    args = ap.parse_args(argv)
    files = {bench: Path(args.results) / f"{bench}.json" for bench in sorted({b for b, _ in TABLES.values()})}
    results = {}
    for bench, path in files.items():
        if path.is_file():
            try:
                results[bench] = json.loads(path.read_text())
            except ValueError as e:
                print(f"perf_page: {path} is not JSON ({e}); run its benchmark again", file=sys.stderr)
                return 2
    if not results:
        print(f"perf_page: no benchmark results in {args.results} ({', '.join(p.name for p in files.values())}); "
              f"run the benchmarks first (see docs/performance.md)", file=sys.stderr)
        return 2
    pages = [Path(p) for p in args.page or ("docs/performance.md", "README.md")]
    try:
        rendered = {p: render(p.read_text(), results) for p in pages}  # all pages checked before any is written
    except ValueError as e:
        print(f"perf_page: {e}; no page was changed", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"perf_page: cannot read {e.filename} ({e.strerror}); pass --page", file=sys.stderr)
        return 2
    for path, (text, _) in rendered.items():
        path.write_text(text)
    kept = sorted({name for _, names in rendered.values() for name in names})
    print(f"updated the tables of {', '.join(map(str, pages))} from {', '.join(str(files[k]) for k in results)}"
          + (f"; left as they were (no JSON): {', '.join(kept)}" if kept else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
