"""``echop prepare``: build (or reuse) the planning info pickles of a dataroot, one per split."""

from __future__ import annotations

import os
from pathlib import Path

from .infos import InfoError, build_infos, load_infos, metadata, save_infos, scene_splits, tables_digest


def split_path(out: str, split: str, n_splits: int) -> Path:
    """``--out`` may hold ``{split}``; otherwise ``_<split>`` is added before the suffix when writing several."""
    if "{split}" in out:
        return Path(out.format(split=split))
    p = Path(out)
    return p if n_splits == 1 else p.with_name(f"{p.stem}_{split}{p.suffix or '.pkl'}")


def open_nuscenes(dataroot: str, version: str):
    """``NuScenes(version, dataroot)`` with clear errors for a wrong dataroot or version."""
    from nuscenes.nuscenes import NuScenes

    root = Path(dataroot)
    if not root.is_dir():
        raise InfoError(f"dataroot {root} does not exist; pass the folder that holds v1.0-*/, samples/ and maps/")
    table_dir = root / version
    if not table_dir.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0-"))
        hint = f"available: {', '.join(found)}" if found else "no v1.0-* table folder is there at all"
        raise InfoError(f"version {version!r} not found in dataroot {root} ({hint}); pass --version accordingly")
    missing = [t for t in ("sample", "sample_data", "scene", "ego_pose", "calibrated_sensor") if not (table_dir / f"{t}.json").exists()]
    if missing:
        raise InfoError(f"{table_dir} holds no nuScenes tables ({', '.join(t + '.json' for t in missing)} missing); "
                        f"is this the right dataroot?")
    try:
        return NuScenes(version, str(root), verbose=False)
    except Exception as e:
        raise InfoError(f"nuscenes-devkit could not load {table_dir}: {type(e).__name__}: {e}") from None


def open_can_bus(dataroot: str, can_root: str | None):
    """CAN bus from ``--can-bus``, else ``<dataroot>/can_bus`` (synthetic) or ``<dataroot>/../can_bus`` (VAD layout)."""
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus

    for cand in ([can_root] if can_root else [dataroot, os.path.dirname(os.path.abspath(dataroot))]):
        if cand and os.path.isdir(os.path.join(cand, "can_bus")):
            return NuScenesCanBus(dataroot=cand)
    if can_root:
        raise InfoError(f"--can-bus {can_root} holds no can_bus/ folder")
    return None


def prepare(dataroot: str, version: str, out: str, splits: tuple[str, ...] = ("train", "val"), can_root: str | None = None,
            with_map: bool = True, progress=None, log=print) -> dict[str, Path]:
    nusc = open_nuscenes(dataroot, version)
    can = open_can_bus(dataroot, can_root)
    if can is None:
        log("no CAN bus expansion found: can_bus vectors will be zeros (pass --can-bus)")
    scenes = scene_splits(nusc, dataroot)
    written = {}
    for split in splits:
        if split not in scenes:
            raise InfoError(f"unknown split {split!r}; this dataset has {', '.join(scenes)}")
        path = split_path(out, split, len(splits))
        if path.exists():
            try:
                _, meta = load_infos(path, dataroot)
                if (meta.get("source") == "echop" and meta.get("version") == version and meta.get("split") == split
                        and meta.get("tables_digest") == tables_digest(dataroot, version)):
                    log(f"{path}: up to date ({meta['num_infos']} samples), reused")
                    written[split] = path
                    continue
                log(f"{path}: built for another version, split or state of the dataset, rebuilding")
            except InfoError as e:
                log(f"{path}: {e}; rebuilding")
        infos = build_infos(nusc, scenes[split], can, with_map, progress)
        save_infos(path, infos, metadata(nusc, split, len(infos)))
        log(f"{path}: {len(infos)} samples from {len(scenes[split])} scenes ({split})")
        written[split] = path
    return written
