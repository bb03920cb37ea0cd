"""The camera pathway's options (docs/cameras.md): finer backbone stages, the frozen-trunk and decoded-image
caches, the ego status in the head and its dropout, the label-free ground-appearance loss, the map's drivable area
as a BEV target."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from echop.data.dataset import PlanningDataset
from echop.data.drivable import DrivableArea
from echop.data.infos import info_lidar_to_global
from echop.model.backbone import Backbone, BackboneConfig
from echop.model.bev_encoder import EGO_MOTION
from echop.model.echop import EGO_STATUS_DIM, EchoP, tiny
from echop.model.ground_appearance import GroundAppearance
from tests.test_model import make_batch


def test_an_earlier_stage_gives_finer_features_and_the_later_stages_are_not_built():
    torch.manual_seed(0)
    x = torch.randn(1, 6, 3, 64, 128)
    for stage, (channels, stride) in {4: (512, 32), 3: (256, 16), 2: (128, 8)}.items():
        cfg = BackboneConfig(depth=18, out_channels=32, out_stage=stage)
        net = Backbone(cfg).eval()
        assert cfg.stride == stride and len(net.layers) == stage and net.lateral.in_channels == channels
        assert net(x).shape == (1, 6, 32, 64 // stride, 128 // stride)
    with pytest.raises(ValueError, match="out_stage must be 1..4"):
        Backbone(BackboneConfig(depth=18, out_stage=5))


def test_the_trunk_cache_changes_no_feature_and_never_keeps_a_training_frame():
    torch.manual_seed(0)
    net = Backbone(BackboneConfig(depth=18, out_channels=32, frozen_stages=4, out_stage=2))
    frames = torch.randn(2, 6, 3, 64, 96)
    want = net.eval()(frames)
    net.cache_trunk(size=3)
    assert torch.equal(net(frames), want) and len(net.trunk_cache) == 2  # one entry per frame (sample)
    assert torch.equal(net(frames[1:]), want[1:])  # served from the cache
    net.train()
    augmented = frames[:1] + 1.0
    net(augmented)  # a training-mode frame is looked up, not stored: an augmented one never comes back
    assert len(net.trunk_cache) == 2
    for k in range(3):
        net.eval()(torch.randn(1, 6, 3, 64, 96))
    assert len(net.trunk_cache) == 3  # the least recently used frames are dropped
    trains = Backbone(BackboneConfig(depth=18, out_channels=32, frozen_stages=1))
    with pytest.raises(ValueError, match="the trunk trains"):
        trains.cache_trunk(size=4)


def test_the_decoded_image_cache_returns_what_decoding_returns(infos):
    from echop.config import load

    train, _, _ = infos
    data = load("tiny", None, []).data
    plain = PlanningDataset(train, replace(data, image_cache=0), train=False)
    cached = PlanningDataset(train, replace(data, image_cache=4), train=False)
    for k in (3, 3, 4):
        a, b = plain[k], cached[k]
        assert torch.equal(a["img"], b["img"]) and torch.equal(a["lidar2img"], b["lidar2img"])
    assert 0 < len(cached.decoded) <= 4
    augmenting = PlanningDataset(train, replace(data, image_cache=4, photometric=True), train=True)
    augmenting[5]
    assert train[5]["token"] not in augmenting.decoded  # the augmented current frame is not kept
    assert train[8]["token"] in augmenting.decoded  # its future frame (never augmented) is


def _ego_batch(model: EchoP, B: int = 2) -> dict:
    batch = make_batch(model.cfg, B=B)
    g = torch.Generator().manual_seed(1)
    batch.update(can_bus=torch.randn(B, 3, 18, generator=g), ego_his_trajs=torch.randn(B, 2, 2, generator=g),
                 ego_lcf_feat=torch.randn(B, 9, generator=g))
    return batch


def test_the_head_reads_the_ego_status_only_with_ego_in_head():
    torch.manual_seed(0)
    model = EchoP(replace(tiny(), ego_in_head=True)).eval()
    assert model.decoder.regress[0].in_features == model.cfg.dim + EGO_STATUS_DIM
    batch = _ego_batch(model)
    moved = dict(batch, ego_lcf_feat=batch["ego_lcf_feat"] + 1.0)  # ego_lcf_feat enters the head only
    with torch.no_grad():
        assert not torch.allclose(model(batch)["traj"], model(moved)["traj"])
        assert model.ego_status(batch).shape == (2, EGO_STATUS_DIM)
    plain = EchoP(tiny()).eval()
    assert plain.ego_status(batch) is None and plain.decoder.regress[0].in_features == plain.cfg.dim
    with pytest.raises(ValueError, match="reads the ego status"):  # never planned with a silent zero ego status
        model.plan(torch.zeros(2, model.cfg.bev_h * model.cfg.bev_w, model.cfg.dim), torch.tensor([0, 1]), model.waypoints)


def test_ego_dropout_hides_the_ego_motion_of_the_chosen_samples_in_training_only():
    torch.manual_seed(0)
    model = EchoP(replace(tiny(), ego_in_head=True, ego_dropout=1.0))
    batch = _ego_batch(model)
    moved = {**batch, "can_bus": batch["can_bus"].clone(), "ego_lcf_feat": batch["ego_lcf_feat"] + 1.0,
             "ego_his_trajs": batch["ego_his_trajs"] + 1.0}
    # everything dropout hides but the translation, which also aligns the previous BEV (the TSA shift)
    moved["can_bus"][:, -1, [k for k in EGO_MOTION if k > 2]] += 1.0
    torch.manual_seed(1)
    a = model.train()(batch)["trajs"]
    torch.manual_seed(1)
    b = model(moved)["trajs"]
    torch.testing.assert_close(a, b)  # every sample hidden: the ego motion does not reach the plan
    with torch.no_grad():
        assert not torch.allclose(model.eval()(batch)["traj"], model(moved)["traj"])  # inference sees it
    # The encoder alone: hiding replaces exactly the motion entries.
    enc = model.encoder
    can = torch.randn(3, 18)
    hidden = can.clone()
    hidden[:, list(EGO_MOTION)] = 0.0
    hide = torch.tensor([True, False, True])
    out = enc.can_bus_embedding(can, hide)
    torch.testing.assert_close(out[[0, 2]], enc.can_bus_embedding(hidden[[0, 2]]))
    torch.testing.assert_close(out[1], enc.can_bus_embedding(can[1:2])[0])


def test_the_ground_appearance_target_is_the_colour_under_each_cell():
    """A camera looking straight down from 10 m (lidar height 10): the left half of its image red, the right half
    green; the cells left of the ego get red, those right of it green, those it does not see are not scored."""
    H = W = 64
    head = GroundAppearance(dim=8, pool=1)
    img = torch.zeros(1, 1, 3, H, W)
    img[..., 0, :, : W // 2] = 1.0
    img[..., 1, :, W // 2:] = 1.0
    # lidar (x right, y forward, z up) -> camera looking down (x right, y backward, z down): 1 px = 0.25 m at 10 m
    R = torch.tensor([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
    K = torch.tensor([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]])
    l2i = torch.eye(4)
    l2i[:3, :3] = K @ R
    l2i = l2i[None, None]
    cells = torch.tensor([[-3.0, 0.0], [3.0, 1.0], [3.0, -2.0], [30.0, 0.0]])  # the last one is out of view
    colour, seen = head.target(img, l2i, cells, torch.tensor([10.0]), (W, H))
    assert seen.tolist() == [[True, True, True, False]]
    torch.testing.assert_close(colour[0, :3], torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 1.0, 0]]))
    bev = torch.randn(1, 4, 8, requires_grad=True)
    loss = head(bev, img, l2i, cells, torch.tensor([10.0]), (W, H))
    loss.backward()
    assert loss > 0 and bev.grad[0, 3].abs().sum() == 0 and bev.grad[0, :3].abs().sum() > 0  # unseen cells: no gradient


def test_the_appearance_loss_enters_the_total_with_its_weight():
    torch.manual_seed(0)
    model = EchoP(replace(tiny(), loss=replace(tiny().loss, appearance=2.0))).train()
    batch = make_batch(model.cfg)
    batch["lidar_height"] = torch.full((2,), 1.84)
    losses = model(batch)["losses"]
    w = model.cfg.loss
    torch.testing.assert_close(losses["total"], w.traj * losses["traj"] + w.futbev * losses["futbev"]
                               + w.curbev * losses["curbev"] + 2.0 * losses["appearance"])
    assert "appearance" in EchoP.TRAINING_ONLY and EchoP(tiny()).appearance is None


def test_the_drivable_target_is_the_maps_drivable_area_under_each_cell(tiny_dataset, infos):
    """Each cell's target is what the devkit's own point query (``layers_on_point``) says of its centre in the
    global frame; the ego stands on the road; only training samples carry the target."""
    from nuscenes.map_expansion.map_api import NuScenesMap

    root, _ = tiny_dataset
    train, _, _ = infos
    cells = EchoP(tiny()).encoder.cell_centres().numpy().astype("float64")  # [HW, 2] lidar
    cells[0] = (0.3, 0.2)  # beside the LiDAR, over the ego: on the road in every frame
    area = DrivableArea(str(root), cells)
    maps, checked = {}, 0
    for info in train[::7]:
        target = area(info)
        assert target.shape == (len(cells),) and target[0]
        m = maps.setdefault(info["map_location"], NuScenesMap(str(root), info["map_location"]))
        M = info_lidar_to_global(info)
        for k in range(0, len(cells), 9):
            x, y = cells[k] @ M[:2, :2].T + M[:2, 3]
            assert target[k] == bool(m.layers_on_point(x, y, ["drivable_area"])["drivable_area"]), (info["token"], k)
            checked += 1
        assert 0 < target.sum() < len(cells)  # road and off-road in view
    assert checked > 100
    sample = PlanningDataset(train, tiny_data(), train=True, drivable=area)[3]
    torch.testing.assert_close(sample["drivable"], torch.from_numpy(area(train[3])).float())
    assert "drivable" not in PlanningDataset(train, tiny_data(), train=False, drivable=area)[3]


def tiny_data():
    from echop.config import load

    return load("tiny", None, []).data


def test_the_drivable_loss_enters_the_total_with_its_weight_and_shapes_the_bev():
    torch.manual_seed(0)
    model = EchoP(replace(tiny(), loss=replace(tiny().loss, drivable=2.0))).train()
    batch = make_batch(model.cfg)
    batch["drivable"] = (torch.rand(2, model.cfg.bev_h * model.cfg.bev_w) < 0.4).float()
    losses = model(batch)["losses"]
    w = model.cfg.loss
    torch.testing.assert_close(losses["total"], w.traj * losses["traj"] + w.futbev * losses["futbev"]
                               + w.curbev * losses["curbev"] + 2.0 * losses["drivable"])
    losses["drivable"].backward()
    assert model.encoder.cams_embeds.grad.abs().sum() > 0  # the target reaches the camera pathway
    assert "drivable" in EchoP.TRAINING_ONLY and EchoP(tiny()).drivable is None


def test_command_repeat_shows_each_turn_by_the_square_root_of_its_rarity():
    from echop.config import load
    from echop.data.dataset import repeat_by_command

    def info(c):
        return {"gt_ego_fut_cmd": [float(k == c) for k in range(3)]}

    infos = [info(2)] * 100 + [info(1)] * 10 + [info(0)] * 4  # 100 straight, 10 left, 4 right
    out = repeat_by_command(infos, list(range(len(infos))))
    assert [out.count(i) for i in (0, 100, 110)] == [1, 4, 5]  # ceil(sqrt(100/100)), ceil(sqrt(10)), ceil(sqrt(25))
    assert sorted(set(out)) == list(range(len(infos))) and len(out) == 100 + 40 + 20
    assert load("tiny", None, ["command_repeat=true"]).command_repeat and not load("paper", None, []).command_repeat


@pytest.mark.parametrize("repeat", [False, True])
def test_training_samples_the_repeated_turns_only_when_asked(infos, monkeypatch, tmp_path, repeat):
    import echop.train
    from echop.config import load
    from echop.data.dataset import repeat_by_command

    class Built(Exception):
        pass

    def dataset(infos, cfg, train, seed, indices, drivable):
        raise Built(indices)

    _, _, paths = infos
    monkeypatch.setattr(echop.train, "PlanningDataset", dataset)
    cfg = load("tiny", None, [f"train_infos={paths['train']}", f"run_dir={tmp_path}", f"command_repeat={str(repeat).lower()}"])
    with pytest.raises(Built) as built:
        echop.train.train(cfg, log=lambda *_: None)
    train_infos = infos[0]
    everything = list(range(len(train_infos)))
    assert built.value.args[0] == (repeat_by_command(train_infos, everything) if repeat else everything)
    assert (len(built.value.args[0]) > len(everything)) == repeat  # the tiny split has turns to repeat


def test_the_ladder_leads_from_the_old_preset_to_the_demo():
    """docs/cameras.md's rung 3 (and 3s) are the demo's EchoP (and SSR), rung 0 the tiny preset before issue 26."""
    from benchmarks.camera_ladder import RUNGS, overrides
    from echop.config import load
    from echop.demo import MODELS, DemoConfig

    epochs = f"optim.epochs={DemoConfig().epochs}"
    for rung, model in (("3", "EchoP"), ("3s", "SSR")):
        assert load("tiny", None, overrides(rung)) == load("tiny", None, [*MODELS[model], epochs])
    old = load("tiny", None, overrides("0"))
    assert (old.model.backbone.out_stage, old.trunk_cache, old.data.photometric, old.optim.epochs) == (4, 0, True, 2)
    assert all(parent is None or parent in RUNGS for _, parent, _, _ in RUNGS.values())
