"""The demo report: ``runs/demo/report.md`` written from ``results.json``.

Every number the report prints is looked up by name in the results; a missing, ``None`` or non-finite one
is a :class:`ReportError` that names it, never an empty or "nan" cell. The same results give the compact
table between the ``demo-results`` markers of the README (``echop report --readme README.md``).

``results.json`` (written by ``echop demo``)::

    {"dataset": {...}, "budget": {...},
     "runs": {"SSR": {"metrics": <metrics.json of echop eval>, "train_seconds": s, "steps": n,
                      "departures": <config.departures>}, "EchoP": {...}, "ego-status MLP": {...}},
     "curves": "curves.png", "figures": {"bev": [...], "cams": [...], "animation": "scene.gif" or null}}
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

from .errors import EchopError
from .labels import COMMANDS
from .metrics import HORIZONS, markdown_table

METHODS = ("SSR", "EchoP")  # the two trained camera models, in table order
EGO = "ego-status MLP"  # trained beside them: what ego status alone reaches, no camera (the AD-MLP lesson)
BASELINE = "constant velocity"  # scored by echop eval beside every model; taken from the EchoP run
ROW_LABELS = {EGO: "ego-status MLP (no camera: ego status alone)"}
README_BEGIN, README_END = "<!-- demo-results:begin -->", "<!-- demo-results:end -->"


class ReportError(EchopError, ValueError):
    """A number or file the report needs is missing; the message names it."""


def number(tree: dict, path: str, where: str) -> float:
    """``tree[a][b]...`` for ``path`` = ``"a.b..."``, required to be a finite number."""
    node = tree
    for key in path.split("."):
        if isinstance(node, dict) and key in node:
            node = node[key]
        elif isinstance(node, list) and key.isdigit() and int(key) < len(node):  # e.g. collisions.3s.0
            node = node[int(key)]
        else:
            raise ReportError(f"{where}: missing number {path!r}")
    if isinstance(node, bool) or not isinstance(node, (int, float)) or not math.isfinite(node):
        raise ReportError(f"{where}: {path!r} is {node!r}, not a finite number")
    return float(node)


def require_open_loop(metrics: dict, where: str) -> dict:
    """Check that ``metrics`` (``aggregate``'s output) holds every cell of the open-loop table; return it."""
    for proto in ("uniad", "vad"):
        for kind in ("L2", "CR"):
            for h in (*HORIZONS, "avg"):
                number(metrics, f"{proto}.{kind}.{h}", where)
    return metrics


def _table_rows(results: dict) -> dict[str, dict]:
    """Open-loop metrics by method: SSR, EchoP, the ego-status MLP, constant velocity."""
    runs = results.get("runs", {})
    missing = [m for m in (*METHODS, EGO) if m not in runs]
    if missing:
        raise ReportError(f"results: no run for {', '.join(missing)}")
    rows = {m: require_open_loop(runs[m].get("metrics", {}).get("model", {}), f"{m} metrics") for m in (*METHODS, EGO)}
    rows[BASELINE] = require_open_loop(runs["EchoP"]["metrics"].get("constant_velocity", {}), "constant-velocity metrics")
    return rows


def _collisions(rows: dict[str, dict]) -> str:
    """Each collision rate with its counts, so that 0.00 % is read against what was scored."""
    lines = ["| method | UniAD: colliding / scored samples at 1 s, 2 s, 3 s | VAD: colliding / scored (sample, step) "
             "pairs up to 3 s |", "|---|---|---|"]
    for name, m in rows.items():
        uni = ", ".join(f"{int(number(m, f'uniad.collisions.{h}.0', name))}/{int(number(m, f'uniad.collisions.{h}.1', name))}"
                        for h in HORIZONS)
        vad = f"{int(number(m, 'vad.collisions.3s.0', name))}/{int(number(m, 'vad.collisions.3s.1', name))}"
        lines.append(f"| {ROW_LABELS.get(name, name)} | {uni} | {vad} |")
    return "\n".join(lines)


def _plans(results: dict) -> str:
    """Whether each model's plan uses its input and follows the command (``plan`` of echop eval)."""
    lines = ["| method | final-position spread (plan / GT) | mean final x, right-turn GT: plan (GT) | "
             "mean final x, left-turn GT: plan (GT) |", "|---|---|---|---|"]
    for name in (*METHODS, EGO):
        where = f"{name} metrics"
        cells = [f"{number(results, f'runs.{name}.metrics.plan.spread', where):.2f}"]
        for c in ("right", "left"):
            key = f"runs.{name}.metrics.plan.final_x.{c}"
            n = int(number(results, f"{key}.samples", where))
            cells.append("no samples" if n == 0 else
                         f"{number(results, f'{key}.plan', where):+.2f} m ({number(results, f'{key}.gt', where):+.2f} m, {n} samples)")
        lines.append(f"| {ROW_LABELS.get(name, name)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _cameras(results: dict) -> str:
    """The camera-reliance diagnostic of echop eval (``camera``) for each camera model."""
    lines = ["| method | L2 avg UniAD, own images (m) | another sample's images (m) | blank images (m) | camera reliance "
             "(another / own) | reliance per command |", "|---|---|---|---|---|---|"]
    for name in METHODS:
        where, c = f"{name} metrics", f"runs.{name}.metrics.camera"
        cells = [f"{number(results, f'{c}.{v}.l2_avg_uniad', where):.3f}" for v in ("own", "other", "blank")]
        cells.append(f"{number(results, f'{c}.reliance', where):.2f}")
        scored = results["runs"][name]["metrics"]["camera"]["own"].get("per_command", {})  # the commands with samples
        cells.append(", ".join(f"{cmd} {number(results, f'{c}.reliance_per_command.{cmd}', where):.2f}"
                               for cmd in COMMANDS if cmd in scored))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _departures(results: dict) -> str:
    """The settings in which the trained camera models depart from the paper's, and why."""
    seen = {}
    for name in METHODS:
        for d in results["runs"][name].get("departures", []):
            seen.setdefault(d["key"], d)
    if not seen:
        return "Both camera models use the paper's settings throughout."
    lines = ["| setting | demo | paper / SSR | why |", "|---|---|---|---|"]
    lines += [f"| `{k}` | {d['value']} | {d['faithful']} | {d['why']} |" for k, d in seen.items()]
    return "\n".join(lines)


def _consistency(results: dict) -> str:
    ssr = number(results, "runs.SSR.metrics.L_curbev", "SSR metrics")
    lines = ["| method | L_curbev (val mean, lower is more consistent) | relative to SSR | BEV spread across samples |",
             "|---|---|---|---|"]
    for m in METHODS:
        v = number(results, f"runs.{m}.metrics.L_curbev", f"{m} metrics")
        spread = number(results, f"runs.{m}.metrics.bev_spread", f"{m} metrics")
        lines.append(f"| {m} | {v:.4f} | {100 * (v / ssr - 1):+.1f} % | {spread:.3f} |")
    return "\n".join(lines)


def _reading(results: dict, rows: dict[str, dict]) -> str:
    """Sentences that follow from the numbers (computed here, never typed by hand)."""
    l2 = {m: r["uniad"]["L2"]["avg"] for m, r in rows.items()}
    e, b, cv, ego = l2["EchoP"], l2["SSR"], l2[BASELINE], l2[EGO]
    cur = {m: number(results, f"runs.{m}.metrics.L_curbev", f"{m} metrics") for m in METHODS}
    out = [f"EchoP's average L2 (UniAD) is {e - b:+.2f} m ({100 * (e / b - 1):+.1f} %) against SSR's and its "
           f"L_curbev {100 * (cur['EchoP'] / cur['SSR'] - 1):+.1f} %.",
           f"Against constant velocity ({cv:.2f} m) SSR reaches {b / cv:.2f}x and EchoP {e / cv:.2f}x; against the "
           f"ego-status MLP ({ego:.2f} m), {b / ego:.2f}x and {e / ego:.2f}x."]
    if min(e, b) > cv:
        spread = max(number(results, f"runs.{m}.metrics.bev_spread", f"{m} metrics") for m in METHODS)
        out.append(f"Neither camera model beats constant velocity with this budget.")
        if spread < 0.1:
            out.append(f"Their BEVs barely vary between samples (spread at most {spread:.3f}): the world-model losses, "
                       "whose target is the same encoder's BEV of the future frame, favour such a nearly constant BEV.")
    return " ".join(out)


def _traffic(results: dict, rows: dict[str, dict]) -> str:
    agents = number(results, "runs.EchoP.metrics.agents_per_keyframe", "EchoP metrics")
    n = int(number(rows[BASELINE], "uniad.collisions.3s.1", BASELINE))
    hits = [int(number(rows[BASELINE], f"uniad.collisions.{h}.0", BASELINE)) for h in HORIZONS]
    return (f"The validation keyframes hold {agents:.2f} scored agents each on average (a box at the first future step, "
            f"inside |x| < 15 m, |y| < 30 m, seen by the LiDAR). Constant velocity, which ignores the vehicles ahead, "
            f"collides in {hits[0]}, {hits[1]} and {hits[2]} of {n} samples at 1, 2 and 3 s (UniAD protocol).")


def _per_command(results: dict) -> str:
    names = (*METHODS, EGO)
    lines = ["| command | samples | " + " | ".join(f"{m} L2 avg (UniAD)" for m in names) + " |", "|---|---|" + "---|" * len(names)]
    for c in COMMANDS:
        where = f"EchoP metrics, command {c}"
        n = int(number(results, f"runs.EchoP.metrics.per_command.{c}.num_samples", where))
        if n == 0:
            lines.append(f"| {c} | 0 | " + " | ".join("–" for _ in names) + " |")
            continue
        vals = [number(results, f"runs.{m}.metrics.per_command.{c}.uniad.L2.avg", f"{m} metrics, command {c}") for m in names]
        lines.append(f"| {c} | {n} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    return "\n".join(lines)


def _file(out: Path, rel, what: str) -> str:
    if not isinstance(rel, str) or not (out / rel).is_file():
        raise ReportError(f"results: the {what} file {rel!r} is missing from {out}")
    return rel


def render(results: dict, out: Path) -> str:
    """The report's markdown; ``out`` is the folder the figure paths are relative to."""
    rows = _table_rows(results)
    steps = {m: int(number(results, f"runs.{m}.steps", m)) for m in (*METHODS, EGO)}
    if len(set(steps.values())) > 1:
        raise ReportError(f"results: the models were trained for different numbers of steps ({steps}); "
                          f"the comparison needs the same budget")
    d, b = results.get("dataset", {}), results.get("budget", {})
    cmd = ", ".join(f"{c} {100 * number(d, f'commands.{c}', 'dataset'):.1f} %" for c in COMMANDS)
    lines = [
        "# echop demo report",
        "",
        f"Synthetic nuScenes-format dataset `{d.get('dataroot', '?')}`: {int(number(d, 'scenes', 'dataset'))} scenes, "
        f"{int(number(d, 'train_samples', 'dataset'))} training and {int(number(d, 'val_samples', 'dataset'))} validation "
        f"keyframes; commands {cmd}; traffic density x{number(d, 'traffic', 'dataset'):g}.",
        f"All three models: preset `{b.get('preset', '?')}`, {int(number(b, 'epochs', 'budget'))} epoch(s) = "
        f"{int(number(b, 'steps', 'budget'))} steps of batch {int(number(b, 'batch_size', 'budget'))}, seed "
        f"{int(number(b, 'seed', 'budget'))}; training took "
        + ", ".join(f"{number(results, f'runs.{m}.train_seconds', m):.0f} s ({m})" for m in (*METHODS, EGO))
        + ". EMA weights are evaluated.",
        "",
        "These are a small model trained for minutes on a small synthetic world: they show the system working end to "
        "end and are not comparable with the paper's nuScenes numbers.",
        "",
        "## Open-loop planning (validation split)",
        "",
        "L2 in metres, collision rate (CR) in %. UniAD protocol: the value at the 1/2/3 s step; VAD protocol: the mean "
        "over the steps up to that horizon (see docs/metrics.md).",
        "",
        markdown_table({ROW_LABELS.get(k, k): v for k, v in rows.items()}),
        "",
        _reading(results, rows),
        "",
        "### Collisions, counted",
        "",
        _traffic(results, rows),
        "",
        _collisions(rows),
        "",
        "### Do the plans use the input and the command?",
        "",
        "The spread is the standard deviation of the planned 3 s position across validation samples over the GT's "
        "(0: the same plan for every input). A plan that follows the command ends right (x > 0) for the samples "
        "whose GT turns right and left (x < 0) for those that turn left.",
        "",
        _plans(results),
        "",
        "### Do the planners use their cameras?",
        "",
        "Each validation sample planned again with the images of another validation sample (that sample's whole "
        "temporal queue, from another scene, under a fixed permutation; its own ego status, command and calibration "
        "kept), and with blank images (no camera signal). A planner that plans from ego status and the command "
        "alone scores the same with another sample's images: a camera reliance of 1.",
        "",
        _cameras(results),
        "",
        "### Settings",
        "",
        "The camera models use the `tiny` preset, whose settings follow the paper except where a short CPU budget "
        "needs otherwise (each is a config flag; the `paper` preset keeps the faithful value; see "
        "docs/why_the_planner_did_not_learn.md):",
        "",
        _departures(results),
        "",
        "### By command",
        "",
        _per_command(results),
        "",
        "## Temporal consistency (L_curbev)",
        "",
        "The current BEV reconstructed by the echo pass (predicted future BEV, reversed command) against the encoder's "
        "current BEV, mean squared error over the validation keyframes. SSR is run through the same echo pass with its "
        "own modules. The BEV spread (per-element standard deviation across validation samples over the elements' "
        "RMS) tells how much the BEV still depends on the input: near 0, every sample gets nearly the same BEV.",
        "",
        _consistency(results),
        "",
        "## Training curves",
        "",
        f"![training curves]({_file(out, results.get('curves'), 'training-curves')})",
        "",
        "## Figures",
        "",
        "BEV view in the style of the paper's Fig. 3 (current LiDAR frame, x right, y forward): map from the dataset's "
        "map annotations, ego in green, agents in red, GT dashed black, EchoP blue, SSR orange. Camera mosaics show the "
        "EchoP plan (magenta) projected onto the ground.",
        "",
    ]
    figs = results.get("figures", {})
    bevs, cams = figs.get("bev") or [], figs.get("cams") or []
    if not bevs or len(bevs) != len(cams):
        raise ReportError("results: the figures list needs as many BEV figures as camera mosaics, at least one")
    for bev, cam in zip(bevs, cams):
        lines += [f"![BEV]({_file(out, bev, 'BEV figure')})", "", f"![cameras]({_file(out, cam, 'camera mosaic')})", ""]
    if figs.get("animation"):
        lines += ["A whole validation scene, keyframe by keyframe:", "",
                  f"![scene]({_file(out, figs['animation'], 'animation')})", ""]
    cl = results.get("closed_loop")
    if cl:
        lines += ["## Closed loop (echop drive)", "",
                  "The same checkpoints driving the synthetic world's simulator (highway-env traffic reacting to the "
                  "ego) through Bench2Drive's PID, scored with Bench2Drive's definitions; one route per scenario family "
                  "and one junction with traffic lights here, so every number rests on 5 routes (the full 60-route "
                  "benchmark: `echop drive --routes v3`). "
                  f"Details: `{cl['results']}`.", "", cl["table"], "",
                  "EchoP on one route (BEV with the plan in magenta beside the front camera):", "",
                  f"![closed loop]({_file(out, cl['gif'], 'closed-loop GIF')})", ""]
    return "\n".join(lines)


def readme_block(results: dict) -> str:
    """The compact results table for the README (between the ``demo-results`` markers)."""
    rows = _table_rows(results)
    lines = ["| method | L2 avg UniAD (m) | CR avg UniAD (%) | collisions at 3 s (UniAD) | L2 avg VAD (m) | CR avg VAD (%) "
             "| L_curbev |", "|---|---|---|---|---|---|---|"]
    for name, m in rows.items():
        cur = (f"{number(results, f'runs.{name}.metrics.L_curbev', f'{name} metrics'):.4f}" if name in METHODS else "–")
        hits = f"{int(number(m, 'uniad.collisions.3s.0', name))}/{int(number(m, 'uniad.collisions.3s.1', name))}"
        lines.append(f"| {ROW_LABELS.get(name, name)} | {m['uniad']['L2']['avg']:.2f} | {m['uniad']['CR']['avg']:.2f} | {hits} | "
                     f"{m['vad']['L2']['avg']:.2f} | {m['vad']['CR']['avg']:.2f} | {cur} |")
    b = results["budget"]
    lines += ["", f"*Written by `make demo` (preset `{b.get('preset')}`, {int(number(b, 'steps', 'budget'))} steps per "
                  f"model, seed {int(number(b, 'seed', 'budget'))}); full report: `runs/demo/report.md`.*"]
    return "\n".join(lines)


def write_report(results: dict, out: Path) -> Path:
    """Write ``report.md`` (and ``results.json``) into ``out``; raises ReportError before writing anything."""
    text = render(results, out)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    path = out / "report.md"
    path.write_text(text + "\n")
    return path


def readme_figure(results: dict, out: Path, dest: Path, which: int = 0) -> Path:
    """The README's picture: BEV figure ``which`` beside its camera mosaic (scaled to the same height)."""
    import cv2
    import numpy as np

    figs = results.get("figures", {})
    if which >= min(len(figs.get("bev") or []), len(figs.get("cams") or [])):
        raise ReportError(f"results: no figure pair {which} to put in the README")
    bev = cv2.imread(str(out / _file(out, figs["bev"][which], "BEV figure")))
    cams = cv2.imread(str(out / _file(out, figs["cams"][which], "camera mosaic")))
    cams = cv2.resize(cams, (round(cams.shape[1] * bev.shape[0] / cams.shape[0]), bev.shape[0]), interpolation=cv2.INTER_AREA)
    dest.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(dest), np.concatenate([bev, cams], axis=1))
    return dest


def update_readme(readme: Path, results: dict) -> None:
    """Replace the text between the README's ``demo-results`` markers with :func:`readme_block`."""
    text = readme.read_text()
    pattern = re.compile(re.escape(README_BEGIN) + ".*?" + re.escape(README_END), re.S)
    if not pattern.search(text):
        raise ReportError(f"{readme} has no {README_BEGIN} ... {README_END} markers to hold the demo results")
    block = f"{README_BEGIN}\n{readme_block(results)}\n{README_END}"
    readme.write_text(pattern.sub(lambda _: block, text))
