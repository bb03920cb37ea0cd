"""Torch ``Dataset`` over planning infos: six images per frame, SSR's temporal queue and the future frame.

Per sample (shapes for Q = 2 history + 1 current frames, N = 6 cameras, H x W after resize and pad):

=====================  ======================  =====================================================
key                    shape                   meaning
=====================  ======================  =====================================================
``img``                [Q, N, 3, H, W] float   normalised RGB; index -1 is the current frame
``lidar2img``          [Q, N, 4, 4]            each frame's LiDAR -> pixel, consistent with resize
``can_bus``            [Q, 18]                 BEVFormer can_bus with temporal deltas (spec 3.5)
``prev_exists``        [Q] bool                False where the frame has no earlier frame in the queue (the first
                                               slot, and a repeated frame at a scene start): the model then runs
                                               that frame without a previous BEV, as BEVFormer's
                                               ``prev_bev_exists``
``future_img``         [N, 3, H, W]            the frame 3 keyframes later (world-model target)
``future_lidar2img``   [N, 4, 4]
``future_can_bus``     [18]                    deltas current -> future (spec 2.2; zero when there is no future)
``future_valid``       [] bool                 False at a scene end: the future is the current frame
``ego_fut_trajs``      [6, 2]                  per-step offsets, current LiDAR frame (x right, y fwd)
``ego_fut_masks``      [6]
``ego_fut_cmd``        [3]                     one-hot [right, left, straight]
``ego_his_trajs``      [2, 2]
``ego_lcf_feat``       [9]
``lidar_height``       []                      the LiDAR's height above the ground (``lidar2ego`` z); training only
``drivable``           [HW] float              1 where the BEV cell's centre lies on the map's drivable area; training
                                               only, with a ``DrivableArea`` (``model.loss.drivable``)
=====================  ======================  =====================================================

In training, with probability ``data.mirror``, every entry is of the sample's mirror image (``data/mirror.py``).

Queue (spec section 4.3): history candidates are the 3 previous keyframes; in training one is dropped
at random (in evaluation the oldest); they are accepted newest to oldest only if from the same scene
and earlier, otherwise the most recently accepted frame (initially the current one) is repeated. So
history never crosses a scene start and never contains a future image (SSR's code repeats the
*future* frame there; we do not).
"""

from __future__ import annotations

import io
from collections import OrderedDict
from dataclasses import dataclass
from typing import NotRequired, TypedDict

import cv2
import numpy as np
import torch
from PIL import Image, UnidentifiedImageError
from pyquaternion import Quaternion
from torch.utils.data import Dataset

from ..errors import EchopError
from .drivable import DrivableArea
from .infos import CAMERAS
from .mirror import SOURCE_CAMERA, mirror_can_bus, mirror_labels, mirror_lidar2img

IMAGENET_MEAN = (123.675, 116.28, 103.53)  # RGB
IMAGENET_STD = (58.395, 57.12, 57.375)


class PlanningSample(TypedDict):
    """One item of ``PlanningDataset`` (shapes in the module docstring; Q = 3, N = 6)."""

    img: torch.Tensor  # [Q, N, 3, H, W]
    lidar2img: torch.Tensor  # [Q, N, 4, 4]
    can_bus: torch.Tensor  # [Q, 18]
    prev_exists: torch.Tensor  # [Q] bool
    future_img: torch.Tensor  # [N, 3, H, W]
    future_lidar2img: torch.Tensor  # [N, 4, 4]
    future_can_bus: torch.Tensor  # [18]
    future_valid: torch.Tensor  # [] bool
    ego_fut_trajs: torch.Tensor  # [6, 2]
    ego_fut_masks: torch.Tensor  # [6]
    ego_fut_cmd: torch.Tensor  # [3]
    ego_his_trajs: torch.Tensor  # [2, 2]
    ego_lcf_feat: torch.Tensor  # [9]
    fut_valid_flag: torch.Tensor  # [] bool
    lidar_height: NotRequired[torch.Tensor]  # [] (m); in training only
    drivable: NotRequired[torch.Tensor]  # [HW]; in training, with a DrivableArea only
    token: str
    scene_token: str
    queue: list[int]  # info indices of the queue frames
    future_index: int | None


@dataclass(frozen=True)
class DataConfig:
    """Image pipeline and queue settings. ``image_size`` is (width, height) after resizing."""

    image_size: tuple[int, int] = (640, 360)
    pad_divisor: int = 32
    history: int = 2
    history_candidates: int = 3
    future_offset: int = 3
    photometric: bool = True  # training only, current frame only
    grid_mask: bool = True  # training only, current frame only
    grid_mask_prob: float = 0.7
    on_corrupt: str = "fail"  # "fail": raise; "skip": drop the sample from its batch and count it
    wrap_yaw_delta: bool = False  # wrap the can_bus yaw delta [17] into [-180, 180) deg (False: BEVFormer's jumps)
    image_cache: int = 0  # decoded frames (six images each) kept in memory, the most recently used, for the frames
    # read without augmentation (history, future, and every frame in evaluation); 0: off
    mirror: float = 0.0  # training only: the probability that a sample is its world's mirror image (data/mirror.py)


class CorruptSample(EchopError, RuntimeError):
    """An image of a sample could not be read; names the sample token and the file."""

    def __init__(self, token: str, path: str, reason: str):
        super().__init__(f"sample {token}: cannot read {path} ({reason}); re-download or regenerate that file, "
                         f"or set data.on_corrupt=skip to skip such samples")
        self.token, self.path = token, path


def lidar2img(cam: dict, scale: tuple[float, float]) -> np.ndarray:
    """[4, 4] LiDAR -> image pixels for one camera info (VAD's construction), after resizing by ``scale``."""
    R = np.asarray(cam["sensor2lidar_rotation"])
    t = np.asarray(cam["sensor2lidar_translation"])
    lidar2cam = np.eye(4)
    lidar2cam[:3, :3] = R.T
    lidar2cam[:3, 3] = -R.T @ t
    K = np.eye(4)
    K[:3, :3] = cam["cam_intrinsic"]
    S = np.diag([scale[0], scale[1], 1.0, 1.0])
    return S @ K @ lidar2cam


def _yaw_deg(info: dict) -> float:
    yaw = Quaternion(info["ego2global_rotation"]).yaw_pitch_roll[0] / np.pi * 180
    return yaw + 360 if yaw < 0 else yaw


def absolute_can_bus(info: dict) -> np.ndarray:
    """The dataset-time can_bus overwrite (spec 3.5): [0:3] translation, [3:7] rotation, [16] yaw rad,
    [17] yaw deg. [3:7] is the real quaternion here, not VAD's (w, w, w, w) broadcasting bug."""
    can = np.array(info["can_bus"], dtype=np.float64)
    can[:3] = info["ego2global_translation"]
    can[3:7] = info["ego2global_rotation"]
    yaw = _yaw_deg(info)
    can[16], can[17] = yaw / 180 * np.pi, yaw
    return can


class PlanningDataset(Dataset):
    """Planning samples from a list of infos (see ``infos.load_infos``)."""

    def __init__(self, infos: list[dict], cfg: DataConfig, train: bool, seed: int = 0, indices: list[int] | None = None,
                 drivable: DrivableArea | None = None):
        """``indices``: the infos that are samples (default all); the others still serve as their history
        and future frames. ``drivable``: in training, each sample also holds its BEV cells' drivable-area target."""
        self.drivable = drivable
        self.infos = infos
        self.indices = list(range(len(infos))) if indices is None else list(indices)
        self.cfg = cfg
        self.train = train
        self.seed = seed
        self.epoch = 0
        self.mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
        self.std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
        self.decoded: OrderedDict[str, tuple[torch.Tensor, torch.Tensor]] = OrderedDict()  # cfg.image_cache

    def __len__(self) -> int:
        return len(self.indices)

    def set_epoch(self, epoch: int) -> None:
        """Augmentation randomness is a function of (seed, epoch, index): reproducible with any workers."""
        self.epoch = epoch

    # ---------------------------------------------------------------------------------- queue
    def queue_indices(self, index: int, rng: np.random.Generator) -> list[int]:
        """History indices (oldest first) + the current index, never crossing the scene start."""
        cur = self.infos[index]
        cands = [i for i in range(index - self.cfg.history_candidates, index)]
        if self.train:
            rng.shuffle(cands)
            cands = sorted(cands[: self.cfg.history])
        else:
            cands = cands[-self.cfg.history:]
        accepted = [index]
        for i in reversed(cands):
            last = self.infos[accepted[0]]
            ok = 0 <= i and self.infos[i]["scene_token"] == cur["scene_token"] and self.infos[i]["frame_idx"] < last["frame_idx"]
            accepted.insert(0, i if ok else accepted[0])
        return accepted

    def future_index(self, index: int) -> int | None:
        j = index + self.cfg.future_offset
        cur = self.infos[index]
        if j < len(self.infos) and self.infos[j]["scene_token"] == cur["scene_token"] and self.infos[j]["frame_idx"] > cur["frame_idx"]:
            return j
        return None

    def queue_can_bus(self, queue: list[int], mirrored: bool = False) -> np.ndarray:
        """[Q, 18] can_bus of the queue frames with BEVFormer's temporal deltas (spec 3.5): translation [0:3]
        and yaw in degrees [17] relative to the previous queue frame, zero for the first. ``wrap_yaw_delta``
        wraps [17] into [-180, 180) (as released it jumps by 360 where the heading crosses 0). ``mirrored``:
        the frames' mirror images (``mirror.mirror_can_bus``)."""
        cans = np.stack([absolute_can_bus(self.infos[i]) for i in queue])
        if mirrored:
            cans = np.stack([mirror_can_bus(c) for c in cans])
        deltas = cans.copy()
        deltas[0, :3], deltas[0, 17] = 0.0, 0.0
        deltas[1:, :3] -= cans[:-1, :3]
        deltas[1:, 17] -= cans[:-1, 17]
        if self.cfg.wrap_yaw_delta:
            deltas[:, 17] = (deltas[:, 17] + 180.0) % 360.0 - 180.0
        return deltas

    # ---------------------------------------------------------------------------------- images
    def _load_images(self, info: dict, rng: np.random.Generator | None, sample_token: str,
                     mirrored: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """[N, 3, H, W] normalised, zero-padded images and [N, 4, 4] lidar2img of one frame; ``rng``: augment;
        ``mirrored``: the frame's mirror image (``data/mirror.py``). Frames read without augmentation come from
        the ``image_cache`` when they are in it (the same tensors)."""
        if rng is not None or self.cfg.image_cache <= 0:
            return self._decode(info, rng, sample_token, mirrored)
        key = info["token"] + ("/mirrored" if mirrored else "")
        if key in self.decoded:
            self.decoded.move_to_end(key)
        else:
            self.decoded[key] = self._decode(info, None, sample_token, mirrored)
            while len(self.decoded) > self.cfg.image_cache:
                self.decoded.popitem(last=False)
        return self.decoded[key]

    def _decode(self, info: dict, rng: np.random.Generator | None, sample_token: str,
                mirrored: bool) -> tuple[torch.Tensor, torch.Tensor]:
        W, H = self.cfg.image_size
        pad_h = -(-H // self.cfg.pad_divisor) * self.cfg.pad_divisor
        pad_w = -(-W // self.cfg.pad_divisor) * self.cfg.pad_divisor
        imgs, l2i = torch.zeros(len(CAMERAS), 3, pad_h, pad_w), np.zeros((len(CAMERAS), 4, 4))
        for n, cam in enumerate(CAMERAS):
            c = info["cams"][SOURCE_CAMERA[cam] if mirrored else cam]
            path = c["data_path"]
            try:  # a file, or (closed loop) the encoded image itself
                with Image.open(io.BytesIO(c["jpeg"]) if "jpeg" in c else path) as im:
                    w0, h0 = im.size
                    im.draft("RGB", (W, H))  # JPEG: decode at the smallest DCT scale >= the target size
                    im = im.convert("RGB").resize((W, H), Image.BILINEAR)
            except (OSError, UnidentifiedImageError, SyntaxError) as e:
                what = "file not found" if isinstance(e, FileNotFoundError) else f"corrupt image: {e}"
                if info["token"] != sample_token:
                    what += f"; it belongs to queue frame {info['token']}"
                raise CorruptSample(sample_token, path, what) from None
            x = torch.from_numpy(np.asarray(im, dtype=np.float32).copy()).permute(2, 0, 1)  # [3, H, W] RGB 0..255
            if rng is not None:
                x = photometric_distortion(x, rng)
            x = (x - self.mean) / self.std
            imgs[n, :, :H, :W] = x.flip(-1) if mirrored else x  # zero padding == the mean colour
            l2i[n] = lidar2img(c, (W / w0, H / h0))
            if mirrored:
                l2i[n] = mirror_lidar2img(l2i[n], W)
        return imgs, torch.from_numpy(l2i).float()

    # ---------------------------------------------------------------------------------- item
    def __getitem__(self, k: int) -> PlanningSample | dict:
        index = self.indices[k]
        rng = np.random.default_rng([self.seed, self.epoch, index])
        try:
            return self._item(index, rng)
        except CorruptSample as e:
            if self.cfg.on_corrupt == "fail":
                raise
            return {"corrupt": e.token, "corrupt_reason": str(e)}

    def _item(self, index: int, rng: np.random.Generator) -> PlanningSample:
        info = self.infos[index]
        mirrored = bool(self.train and self.cfg.mirror > 0 and rng.uniform() < self.cfg.mirror)  # no draw when off
        queue = self.queue_indices(index, rng)
        imgs, l2is = [], []
        for q, i in enumerate(queue):
            current = q == len(queue) - 1
            aug = rng if (self.train and self.cfg.photometric and current) else None
            img, l2i = self._load_images(self.infos[i], aug, info["token"], mirrored)
            if current and self.train and self.cfg.grid_mask and rng.uniform() < self.cfg.grid_mask_prob:
                img = grid_mask(img, rng)
            imgs.append(img), l2is.append(l2i)
        prev_exists = [q > 0 and queue[q] != queue[q - 1] for q in range(len(queue))]
        j = self.future_index(index)
        f_img, f_l2i = (imgs[-1], l2is[-1]) if j is None else self._load_images(self.infos[j], None, info["token"], mirrored)
        cans = self.queue_can_bus(queue + [index if j is None else j], mirrored)  # SSR's queue [h1, h2, current, future]
        cans, f_can = cans[:-1], cans[-1]
        extra = {"lidar_height": torch.tensor(float(info["lidar2ego_translation"][2]))} if self.train else {}
        if self.train and self.drivable is not None:
            extra["drivable"] = torch.from_numpy(self.drivable(info, mirrored)).float()
        fut, his, cmd, lcf = info["gt_ego_fut_trajs"], info["gt_ego_his_trajs"], info["gt_ego_fut_cmd"], info["gt_ego_lcf_feat"]
        if mirrored:
            fut, his, cmd, lcf = mirror_labels(fut, his, cmd, lcf)
        return PlanningSample(**extra, **{
            "img": torch.stack(imgs), "lidar2img": torch.stack(l2is),
            "can_bus": torch.from_numpy(cans).float(), "prev_exists": torch.tensor(prev_exists),
            "future_img": f_img, "future_lidar2img": f_l2i, "future_can_bus": torch.from_numpy(f_can).float(),
            "future_valid": torch.tensor(j is not None),
            "ego_fut_trajs": torch.as_tensor(fut, dtype=torch.float32),
            "ego_fut_masks": torch.as_tensor(info["gt_ego_fut_masks"], dtype=torch.float32),
            "ego_fut_cmd": torch.as_tensor(cmd, dtype=torch.float32),
            "ego_his_trajs": torch.as_tensor(his, dtype=torch.float32),
            "ego_lcf_feat": torch.as_tensor(lcf, dtype=torch.float32),
            "fut_valid_flag": torch.tensor(bool(info["fut_valid_flag"])),
            "token": info["token"], "scene_token": info["scene_token"], "queue": queue, "future_index": j,
        })


def subset_indices(infos: list[dict], size: int) -> list[int]:
    """All info indices when ``size`` is 0; else ``size`` of the samples with a complete future (those that
    are scored), spread evenly over the infos: the samples of an overfitting check, the same for training
    and evaluation."""
    if size <= 0:
        return list(range(len(infos)))
    scored = [i for i, info in enumerate(infos) if info["fut_valid_flag"]]
    if size >= len(scored):
        return scored
    return [scored[int(k)] for k in np.linspace(0, len(scored) - 1, size).round()]


def repeat_by_command(infos: list[dict], indices: list[int]) -> list[int]:
    """Repeat-factor sampling by command (LVIS's rule, with the command as the class): each sample of ``indices``
    appears ceil(sqrt(n_max / n_c)) times, n_c being the count of its command and n_max that of the most frequent
    one. On the demo's training split (405 straight, 50 left, 25 right) that is 1, 3 and 5 times: an epoch shows the
    turns about 3 to 5 times as often. ``TrainConfig.command_repeat``; a departure from SSR's uniform sampling."""
    cmd = [int(np.argmax(infos[i]["gt_ego_fut_cmd"])) for i in indices]
    counts = np.bincount(cmd, minlength=3)
    repeat = np.ceil(np.sqrt(counts.max() / np.maximum(counts, 1))).astype(int)
    return [i for i, c in zip(indices, cmd) for _ in range(repeat[c])]


def collate(batch: list[dict]) -> dict:
    """Stack tensors; strings and index lists become lists. Corrupt samples (``on_corrupt=skip``) are
    dropped and reported in ``skipped`` (their tokens)."""
    skipped = [b["corrupt"] for b in batch if "corrupt" in b]
    batch = [b for b in batch if "corrupt" not in b]
    out: dict = {"skipped": skipped}
    if not batch:
        return out
    for k in batch[0]:
        vals = [b[k] for b in batch]
        out[k] = torch.stack(vals) if isinstance(vals[0], torch.Tensor) else vals
    return out


class SkippedSamples:
    """Counts the corrupt samples that ``collate`` dropped (``on_corrupt="skip"``), for the end-of-run report."""

    def __init__(self):
        self.tokens: list[str] = []

    def update(self, batch: dict) -> None:
        self.tokens.extend(batch["skipped"])

    def report(self) -> str:
        if not self.tokens:
            return "corrupt samples skipped: 0"
        shown = ", ".join(self.tokens[:10]) + (" ..." if len(self.tokens) > 10 else "")
        return f"corrupt samples skipped: {len(self.tokens)} ({shown})"


# -------------------------------------------------------------------------------------- augmentation
def photometric_distortion(img: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """mmdet3d's PhotoMetricDistortionMultiViewImage on one RGB image [3, H, W] in 0..255 (no clipping):
    brightness, contrast (before or after the HSV steps), saturation, hue, random channel swap."""
    if rng.uniform() < 0.5:
        img = img + float(rng.uniform(-32, 32))
    contrast_first = rng.uniform() < 0.5
    if contrast_first and rng.uniform() < 0.5:
        img = img * float(rng.uniform(0.5, 1.5))
    do_sat, do_hue = rng.uniform() < 0.5, rng.uniform() < 0.5
    if do_sat or do_hue:
        hsv = cv2.cvtColor(img.permute(1, 2, 0).numpy(), cv2.COLOR_RGB2HSV)  # float: H in degrees, S in 0..1
        if do_sat:
            hsv[..., 1] *= float(rng.uniform(0.5, 1.5))
        if do_hue:
            hsv[..., 0] = (hsv[..., 0] + float(rng.uniform(-18, 18))) % 360
        img = torch.from_numpy(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)).permute(2, 0, 1)
    if not contrast_first and rng.uniform() < 0.5:
        img = img * float(rng.uniform(0.5, 1.5))
    if rng.uniform() < 0.5:
        img = img[torch.from_numpy(rng.permutation(3))]
    return img


def grid_mask(imgs: torch.Tensor, rng: np.random.Generator, ratio: float = 0.5) -> torch.Tensor:
    """GridMask as configured in BEVFormer/VAD/SSR (use_h, use_w, rotate 1, ratio 0.5, mode 1): zero a
    regular grid of squares, with a random period and offset, in every image [N, 3, H, W]."""
    _, _, H, W = imgs.shape
    d = int(rng.integers(2, max(3, min(H, W))))
    ell = max(1, min(int(d * ratio + 0.5), d - 1))
    st_h, st_w = int(rng.integers(d)), int(rng.integers(d))
    keep = torch.ones(H, W)
    ys = (torch.arange(H) - st_h) % d < ell
    xs = (torch.arange(W) - st_w) % d < ell
    keep[ys, :] = 0
    keep[:, xs] = 0
    keep = 1 - keep  # mode 1: keep the stripes, drop the cells between them
    return imgs * keep
