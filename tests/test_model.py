"""The EchoP model: shapes, overfitting, the echo pass's gradients, inference equivalence, determinism."""

from __future__ import annotations

import pytest
import torch

from echop.model.echop import REVERSED_COMMAND, EchoP, build, paper, tiny
from echop.model.winograd import WinogradConv2d


def make_batch(cfg, B=2, Q=3, seed=0):
    """A synthetic batch with a forward-looking pinhole camera rig (lidar y forward -> camera z)."""
    g = torch.Generator().manual_seed(seed)
    H, W = cfg.padded_hw
    to_cam = torch.tensor([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
    K = torch.tensor([[W / 2, 0, W / 2, 0], [0, W / 2, H / 2, 0], [0, 0, 1.0, 0], [0, 0, 0, 1]])
    l2i = K @ to_cam
    return {"img": torch.randn(B, Q, 6, 3, H, W, generator=g), "lidar2img": l2i.repeat(B, Q, 6, 1, 1),
            "can_bus": torch.zeros(B, Q, 18), "prev_exists": torch.arange(Q).expand(B, Q) > 0,
            "future_img": torch.randn(B, 6, 3, H, W, generator=g),
            "future_lidar2img": l2i.repeat(B, 6, 1, 1), "future_can_bus": torch.zeros(B, 18),
            "future_valid": torch.ones(B, dtype=torch.bool), "ego_fut_cmd": torch.eye(3)[torch.arange(B) % 3],
            "ego_fut_trajs": torch.randn(B, 6, 2, generator=g), "ego_fut_masks": torch.ones(B, 6)}


def test_tiny_shapes_losses_and_batch_size():
    torch.manual_seed(0)
    model = build("tiny").train()
    out = model(make_batch(model.cfg, B=3))
    assert out["trajs"].shape == (3, 3, 6, 2) and out["traj"].shape == (3, 6, 2)
    assert out["bev"].shape == (3, 16 * 16, 128)
    assert set(out["losses"]) == {"traj", "futbev", "curbev", "total"}
    w = model.cfg.loss
    expect = w.traj * out["losses"]["traj"] + w.futbev * out["losses"]["futbev"] + w.curbev * out["losses"]["curbev"]
    torch.testing.assert_close(out["losses"]["total"], expect)
    model.eval()
    assert "losses" not in model(make_batch(model.cfg, B=3))


def test_paper_preset_forward_on_cpu():
    torch.manual_seed(0)
    model = EchoP(paper()).eval()
    counts = model.parameter_counts()
    assert 30e6 < counts["params_inference"] < 34e6  # the paper's ~32 M at inference
    with torch.no_grad():
        out = model(make_batch(model.cfg, B=1, Q=1))
    assert out["traj"].shape == (1, 6, 2) and out["bev"].shape == (1, 100 * 100, 256)
    assert model.cfg.padded_hw == (384, 640)


def test_a_frame_without_prev_exists_is_encoded_without_the_previous_bev():
    """BEVFormer's prev_bev_exists: in one batch, a sample at a scene start (prev_exists False for its current
    frame) gets exactly the plan of its current frame alone, while its neighbour keeps its history."""
    torch.manual_seed(0)
    model = build("tiny").eval()
    batch = make_batch(model.cfg, B=2, Q=3)
    batch["prev_exists"] = torch.tensor([[False, True, True], [False, False, False]])
    pick = lambda b, q: {k: v[b:b + 1, q] if k in ("img", "lidar2img", "can_bus", "prev_exists") else v[b:b + 1]
                         for k, v in batch.items()}
    with torch.no_grad():
        both = model(batch)["trajs"]
        alone_with_history = model(pick(0, slice(None)))["trajs"]
        alone_current_only = model(pick(1, slice(2, 3)))["trajs"]
        with_history = model(dict(pick(1, slice(None)), prev_exists=torch.tensor([[False, True, True]])))["trajs"]
    torch.testing.assert_close(both[0:1], alone_with_history, atol=1e-5, rtol=0)
    torch.testing.assert_close(both[1:2], alone_current_only, atol=1e-5, rtol=0)
    assert (with_history - alone_current_only).abs().max() > 1e-3  # the history does change the plan


def test_prepared_for_inference_plans_the_same_and_refuses_to_train():
    torch.manual_seed(0)
    model = build("tiny").eval()
    for m in model.backbone.modules():  # non-trivial statistics, as a trained backbone has
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.normal_(0, 0.2), m.running_var.uniform_(0.5, 2.0), m.weight.data.uniform_(0.5, 1.5)
    batch = make_batch(model.cfg, B=2, Q=3)
    with torch.no_grad():
        before = model(batch)["trajs"]
        model.prepare_for_inference()
        after = model(batch)["trajs"]
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    assert any(isinstance(m, WinogradConv2d) for m in model.backbone.modules())  # on the CPU, by default
    torch.testing.assert_close(after, before, atol=1e-4, rtol=0)
    with pytest.raises(RuntimeError, match="prepared for inference"):
        model.train()


def test_prepared_model_plans_under_bf16_autocast_with_a_history():
    """The folded TSA's products run under autocast (benchmarks.bench_gpu's bf16 latency): with a previous BEV
    its two halves are summed, in bf16, to about the fp32 plan (0.6 % of its largest entry off; 3.8 % while
    the pillars, SCA's points and the taps' rows were bf16 arithmetic)."""
    torch.manual_seed(0)
    model = build("tiny").eval().prepare_for_inference(winograd=False)
    batch = make_batch(model.cfg, B=1, Q=3)
    with torch.inference_mode():
        fp32 = model(batch)["trajs"]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            bf16 = model(batch)["trajs"]
    assert bool(batch["prev_exists"][:, -1].all())  # the last frame is encoded with its previous BEV
    torch.testing.assert_close(bf16.float(), fp32, atol=0.02 * float(fp32.abs().max()), rtol=0)


def test_under_bf16_autocast_the_pillars_and_scas_points_stay_float32(monkeypatch):
    """The pillar projection runs outside autocast (BEVFormer's ``force_fp32`` point_sampling) and SCA's inference
    points are float32: as bf16 products, pixel coordinates near 1 000 would move by up to 4 px."""
    from benchmarks.bench_model import nuscenes_batch

    import echop.model.bev_encoder as bev_encoder

    torch.manual_seed(0)
    model = build("tiny").eval()
    batch = nuscenes_batch(model.cfg, B=1, Q=1)
    l2i, hw = batch["lidar2img"][:, -1], batch["img"].shape[-2:]
    uv, visible = model.encoder.pillars_in_cameras(l2i, hw)
    points = []
    gather = bev_encoder.ms_deform_attn_gather
    monkeypatch.setattr(bev_encoder, "ms_deform_attn_gather", lambda v, s, loc, *a, **k: points.append(loc) or gather(v, s, loc, *a, **k))
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        uv_amp, visible_amp = model.encoder.pillars_in_cameras(l2i, hw)
        model(batch)
    assert torch.equal(uv_amp, uv) and torch.equal(visible_amp, visible)
    assert points and all(loc.dtype == torch.float32 for loc in points)


def test_compiled_for_inference_plans_the_same_with_and_without_history():
    """prepare_for_inference(compile=True): the backbone and encoder compiled with frozen weights plan as the
    eager model, for a batch whose samples have a history and one that has none (three compiled graphs)."""
    torch.manual_seed(0)
    model = build("tiny").eval()
    batch = make_batch(model.cfg, B=2, Q=3)
    batch["prev_exists"] = torch.tensor([[False, True, True], [False, False, False]])
    with torch.no_grad():
        before = model(batch)["trajs"]
        model.prepare_for_inference(compile=True)
        after = model(batch)["trajs"]
    assert model.encoder._compiled_call_impl is not None and model.backbone._compiled_call_impl is not None
    torch.testing.assert_close(after, before, atol=1e-4, rtol=0)
    assert (before[0] - before[1]).abs().max() > 1e-3  # the two samples differ: the comparison is not vacuous


def test_overfits_one_batch():
    torch.manual_seed(0)
    model = build("tiny", cfc=False).train()
    batch = make_batch(model.cfg, B=2, Q=1)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=2e-3)
    losses = []
    for _ in range(60):
        loss = model(batch)["losses"]
        opt.zero_grad()
        (loss["traj"]).backward()
        opt.step()
        losses.append(float(loss["traj"].detach()))
    # at lr 2e-3 the last steps oscillate (0.010-0.023 by the thread count): their mean, against the first
    assert sum(losses[-10:]) / 10 < 0.1 * losses[0]


def test_echo_loss_reaches_the_shared_modules():
    torch.manual_seed(0)
    model = build("tiny").train()
    # MLN starts as an identity (zero gamma/beta weights), so the trajectory's influence, and with it the
    # gradient into the decoder, appears after the first update; emulate a trained MLN.
    torch.nn.init.normal_(model.world.mln.gamma.weight, std=1e-2)
    losses = model(make_batch(model.cfg))["losses"]
    shared = {"scene": model.scene, "decoder": model.decoder, "world": model.world, "echo_waypoints": model.echo_waypoints,
              "encoder": model.encoder}
    grads = torch.autograd.grad(losses["curbev"], [p for m in shared.values() for p in m.parameters()], allow_unused=True)
    i = 0
    for name, m in shared.items():
        n = len(list(m.parameters()))
        assert any(g is not None and g.abs().sum() > 0 for g in grads[i : i + n]), name
        i += n
    # The trajectory loss alone never reaches the world model.
    g = torch.autograd.grad(losses["traj"], list(model.world.parameters()), allow_unused=True)
    assert all(x is None for x in g)


def test_inference_identical_with_and_without_cfc():
    torch.manual_seed(0)
    echop = build("tiny", cfc=True).eval()
    ssr = build("tiny", cfc=False).eval()
    ssr.load_state_dict(echop.state_dict())
    batch = make_batch(echop.cfg)
    with torch.no_grad():
        a, b = echop(batch), ssr(batch)
    assert torch.equal(a["trajs"], b["trajs"]) and torch.equal(a["bev"], b["bev"])


def test_reversed_command():
    assert REVERSED_COMMAND == (1, 0, 2)  # right <-> left, straight kept
    model = build("tiny")
    assert model.reverse[torch.tensor([0, 1, 2])].tolist() == [1, 0, 2]


def test_determinism_with_a_fixed_seed():
    runs = []
    for _ in range(2):
        torch.manual_seed(7)
        model = build("tiny").train()
        runs.append({k: float(v.detach()) for k, v in model(make_batch(model.cfg, seed=3))["losses"].items()})
    assert runs[0] == runs[1]
    assert tiny().cfc and not build("tiny", cfc=False).cfg.cfc


def test_info_command(capsys):
    import json

    from echop import cli

    assert cli.main(["info", "--config", "tiny"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["params_training_only"] > 0 and info["params_inference"] > info["params_training_only"]
    assert info["model"]["cfc"] is True
    assert cli.main(["info", "--config", "huge"]) == 2 and "unknown config" in capsys.readouterr().err


def test_offset_stats_per_command_and_step_by_hand():
    from echop.model.planner import MIN_OFFSET_STD, offset_stats

    trajs = torch.zeros(4, 6, 2)
    trajs[0, :, 0], trajs[1, :, 0] = 1.0, 3.0  # two right turns: x offsets 1 and 3 at every step
    trajs[2:, :, 1] = torch.tensor([[4.0], [6.0]])  # two straight drives: y offsets 4 and 6
    masks = torch.ones(4, 6)
    masks[1, 5] = 0  # the second right turn has no last step
    mean, std = offset_stats(trajs, masks, [0, 0, 2, 2])
    assert mean.shape == std.shape == (3, 6, 2)
    torch.testing.assert_close(mean[0, 0], torch.tensor([2.0, 0.0]))
    torch.testing.assert_close(std[0, 0], torch.tensor([2**0.5, MIN_OFFSET_STD]))  # sample std, floored
    torch.testing.assert_close(mean[2, 3], torch.tensor([0.0, 5.0]))
    # one right turn left at step 5 and no left turn at all: both take every command's statistics there
    torch.testing.assert_close(mean[0, 5], torch.tensor([1 / 3, 10 / 3]))  # samples 0, 2, 3
    torch.testing.assert_close(mean[1, 2], trajs[:, 2].mean(0))


def test_normalised_head_starts_each_mode_at_its_commands_mean():
    torch.manual_seed(0)
    model = build("tiny", traj_norm=True).eval()
    mean = torch.tensor([[1.0, 4.0], [-1.0, 4.0], [0.0, 6.0]])[:, None].expand(3, 6, 2)
    model.decoder.set_offset_stats(mean, torch.full((3, 6, 2), 1e-4))  # spreads ~0: the output is the mean
    with torch.no_grad():
        trajs = model(make_batch(model.cfg, B=2))["trajs"]
    torch.testing.assert_close(trajs, mean[None].expand(2, 3, 6, 2), atol=1e-2, rtol=0)
    assert "decoder.offset_mean" in model.state_dict() and "decoder.offset_mean" not in build("tiny", traj_norm=False).state_dict()


def test_world_model_grad_scales_what_the_bev_losses_send_into_the_trunk():
    def grads(scale):
        torch.manual_seed(0)
        model = build("tiny", world_model_grad=scale, cfc=False).train()
        torch.nn.init.normal_(model.world.mln.gamma.weight, std=1e-2)  # let the trajectory matter to MLN
        loss = model(make_batch(model.cfg))["losses"]["futbev"]
        trunk = [*model.encoder.parameters(), *model.scene.parameters(), *model.decoder.parameters()]
        g = torch.autograd.grad(loss, trunk + list(model.world.parameters()), allow_unused=True)
        flat = lambda gs: torch.cat([x.flatten() for x in gs if x is not None]) if any(x is not None for x in gs) else torch.zeros(1)
        return flat(g[: len(trunk)]), flat(g[len(trunk):]), float(loss.detach())

    trunk1, world1, loss1 = grads(1.0)
    trunk_h, world_h, loss_h = grads(0.25)
    trunk0, world0, loss0 = grads(0.0)
    assert loss1 == loss_h == loss0  # the forward pass is unchanged
    torch.testing.assert_close(trunk_h, 0.25 * trunk1)  # a quarter of the gradient reaches the trunk
    assert float(trunk0.abs().sum()) == 0 and float(trunk1.abs().sum()) > 0
    torch.testing.assert_close(world0, world1)  # the world model itself trains the same


def test_training_statistics_normalise_can_bus_and_trajectories(infos):
    """set_training_stats: can_bus mean/std of the training samples' current frames, GT offsets per command
    and step; the encoder then embeds the standardised can_bus."""
    import numpy as np

    from echop.data.dataset import DataConfig, PlanningDataset
    from echop.model.planner import offset_stats
    from echop.train import MIN_CAN_BUS_STD, set_training_stats

    train_infos = infos[0]
    dataset = PlanningDataset(train_infos, DataConfig(image_size=(128, 64), wrap_yaw_delta=True), train=True)
    torch.manual_seed(0)
    model = build("tiny")
    set_training_stats(model, dataset)
    rng = np.random.default_rng(0)
    cans = torch.tensor(np.stack([dataset.queue_can_bus(dataset.queue_indices(i, rng))[-1] for i in range(len(train_infos))]))
    torch.testing.assert_close(model.encoder.can_bus_mean, cans.mean(0).float())
    torch.testing.assert_close(model.encoder.can_bus_std, cans.std(0).clamp(min=MIN_CAN_BUS_STD).float())
    assert float(cans[:, 13].std()) > 1.0  # the forward speed varies, and is standardised by its own spread
    mean, std = offset_stats([i["gt_ego_fut_trajs"] for i in train_infos], [i["gt_ego_fut_masks"] for i in train_infos],
                             [int(np.argmax(i["gt_ego_fut_cmd"])) for i in train_infos])
    torch.testing.assert_close(model.decoder.offset_mean, mean)
    torch.testing.assert_close(model.decoder.offset_std, std)
    x = cans[:4].float()
    with torch.no_grad():
        torch.testing.assert_close(model.encoder.can_bus_embedding(x),
                                   model.encoder.can_bus_mlp((x - model.encoder.can_bus_mean) / model.encoder.can_bus_std))


def test_tsa_heads_sample_their_own_directions_in_both_queue_frames():
    """BEVFormer's TSA initialisation: head m of either queue frame samples along angle 2*pi*m/M (the bias is
    laid out [heads, queue, points]; reading it queue-major would give pairs of heads the same direction)."""
    from echop.model.bev_encoder import TemporalSelfAttention

    heads, points = 4, 2
    tsa = TemporalSelfAttention(dim=16, heads=heads, points=points, dropout=0.0)
    off, w = tsa.sampling(torch.randn(1, 5, 16), torch.randn(1, 5, 16), torch.randn(1, 5, 16))  # [1, 5, 2, M, 1, P, 2]
    expected = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])  # angle m * 90 deg, max-normalised
    for frame in range(2):
        for p in range(points):
            torch.testing.assert_close(off[0, 0, frame, :, 0, p], expected * (p + 1), atol=1e-6, rtol=0)
    torch.testing.assert_close(w.sum(-1), torch.ones(1, 5, 2, heads, 1))


def test_tsa_value_is_the_layer0_query_when_a_previous_bev_exists():
    """BEVFormer stacks [prev BEV, layer-0 query] once as every layer's TSA value; without a previous BEV
    each layer's value is its own input (spec architecture.md 4.2)."""
    from echop.model.bev_encoder import BEVEncoder
    from echop.model.echop import PC_RANGE

    torch.manual_seed(0)
    enc = BEVEncoder(dim=16, bev_h=4, bev_w=4, pc_range=PC_RANGE, layers=2, heads=2, ffn=32, tsa_points=2, sca_points=4,
                     num_z=2, num_cams=2, dropout=0.0).eval()
    seen = {}
    enc.layers[1].tsa.value_proj.register_forward_hook(lambda m, i, o: seen.__setitem__("value", i[0]))
    enc.layers[1].register_forward_pre_hook(lambda m, a: seen.__setitem__("input", a[0]))
    feats, l2i, can = torch.randn(1, 2, 16, 3, 5), torch.eye(4).expand(1, 2, 4, 4), torch.randn(1, 18)
    first = enc.bev_embedding[None] + enc.can_bus_embedding(can)[:, None]  # [1, HW, C]
    with torch.no_grad():
        prev = torch.randn(1, 16, 16)
        enc(feats, l2i, can, (96, 160), prev_bev=prev)
        value = seen["value"][0]  # [queue frame, HW, C] of sample 0
        torch.testing.assert_close(value[0], prev[0])
        torch.testing.assert_close(value[1], first[0])
        enc(feats, l2i, can, (96, 160))  # no previous BEV: both frames are the layer's input, projected once
        value = seen["value"][0]  # [HW, C]
        torch.testing.assert_close(value, seen["input"][0])
        assert not torch.allclose(value, first[0])


def test_without_a_previous_bev_tsa_is_the_queue_of_the_query_twice():
    """No previous BEV: TSA reads one value map with the 2P points of both queue frames, which is BEVFormer's
    two-frame queue [query, query] (value projected twice, two levels) to rounding."""
    from echop.model.bev_encoder import TemporalSelfAttention

    torch.manual_seed(0)
    tsa, (H, W) = TemporalSelfAttention(dim=16, heads=2, points=2, dropout=0.0).eval(), (4, 5)
    with torch.no_grad():  # off the initialisation (whose weights are zero: uniform points)
        for lin in (tsa.offsets, tsa.weights):
            lin.weight.normal_(0, 0.3), lin.bias.normal_(0, 0.5)
    query, pos = torch.randn(2, H * W, 16), torch.randn(2, H * W, 16)
    i, j = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    ref = torch.stack([(j.flatten() + 0.5) / W, (i.flatten() + 0.5) / H], -1)
    shift = torch.tensor([[0.1, -0.05], [0.0, 0.2]])
    with torch.no_grad():
        one_map = tsa(query, pos, None, ref, shift, (H, W), query)
        queue = tsa(query, pos, query, ref, shift, (H, W), query)
    torch.testing.assert_close(one_map, queue, atol=1e-6, rtol=0)
    assert (one_map - query).abs().max() > 0.1  # the attention adds something


def test_softmax_over_points_is_the_softmax_of_the_last_dimension():
    from echop.model.bev_encoder import softmax_over_points

    logits = torch.randn(2, 7, 3, 2, 1, 24)[..., 4:]  # a strided slice, as the folded TSA's logits are
    out = softmax_over_points(logits)
    assert out.shape == logits.shape
    torch.testing.assert_close(out, logits.softmax(-1), atol=1e-7, rtol=0)


def test_prepared_encoder_folds_the_positional_embedding_and_encodes_the_same():
    """BEVEncoder.prepare_for_inference: each TSA computes its sampling layers' share of the positional
    embedding once; the BEV is the unprepared encoder's without, with and with a partial previous BEV."""
    import copy

    torch.manual_seed(0)
    model = build("tiny").eval()
    enc = model.encoder
    with torch.no_grad():
        for layer in enc.layers:
            for lin in (layer.tsa.offsets, layer.tsa.weights):
                lin.weight.normal_(0, 0.05), lin.bias.normal_(0, 0.5)
    prepared = copy.deepcopy(enc)
    prepared.prepare_for_inference()
    assert all(layer.tsa.folded for layer in prepared.layers) and not enc.layers[0].tsa.folded
    batch = make_batch(model.cfg, B=2, Q=1)
    img, l2i, can = batch["img"][:, -1], batch["lidar2img"][:, -1], batch["can_bus"][:, -1]
    with torch.no_grad():
        feats = model.backbone(img)
        prev = torch.randn(2, enc.bev_h * enc.bev_w, enc.dim)
        bevs = []
        for p, valid in ((None, None), (prev, None), (prev, torch.tensor([True, False]))):
            before = enc(feats, l2i, can, img.shape[-2:], p, valid)
            torch.testing.assert_close(prepared(feats, l2i, can, img.shape[-2:], p, valid), before, atol=1e-5, rtol=0)
            bevs.append(before)
    assert (bevs[1] - bevs[0]).abs().max() > 1e-3  # the history reaches the BEV: the cases differ


def test_the_echo_pass_plans_with_the_reversed_command_from_the_predicted_future():
    """A training forward calls ``plan`` twice: on B_t with the command, then (the echo) on the world model's
    predicted future with right <-> left swapped, straight kept, and the echo's own waypoint queries."""
    torch.manual_seed(0)
    model = build("tiny").train()
    calls, plan, world = [], model.plan, model.world.forward

    def spy_plan(bev, cmd, queries, ego=None):
        calls.append((bev, cmd.clone(), queries))
        return plan(bev, cmd, queries, ego)

    futures = []

    def spy_world(*a, **k):
        futures.append(world(*a, **k))
        return futures[-1]

    model.plan, model.world.forward = spy_plan, spy_world
    out = model(make_batch(model.cfg, B=3))  # commands right, left, straight
    assert len(calls) == 2
    (bev0, cmd0, q0), (bev1, cmd1, q1) = calls
    assert bev0 is out["bev"] and cmd0.tolist() == [0, 1, 2] and q0 is model.waypoints
    assert bev1 is futures[0] and cmd1.tolist() == [1, 0, 2] and q1 is model.echo_waypoints
    model.eval()
    calls.clear()
    model(make_batch(model.cfg, B=3))
    assert len(calls) == 1  # inference: no echo


def test_consistency_is_the_cycle_computed_by_hand():
    torch.manual_seed(0)
    model = build("tiny").eval()
    bev, cmd = torch.randn(2, 16 * 16, 128), torch.tensor([0, 2])
    with torch.no_grad():
        trajs, s, _ = model.plan(bev, cmd, model.waypoints)
        fut = model.world(s, trajs[torch.arange(2), cmd], original=bev)
        rev = torch.tensor([1, 2])  # right -> left, straight -> straight
        e_trajs, e_s, _ = model.plan(fut, rev, model.echo_waypoints)
        cur = model.world(e_s, e_trajs[torch.arange(2), rev], original=fut)
        expected = ((cur - bev) ** 2).flatten(1).mean(1)
    torch.testing.assert_close(model.consistency(bev, cmd), expected)


def test_tsa_shift_brings_the_previous_bev_onto_the_same_world_cell():
    """The ego moves by d in the global frame (can_bus[0:2], heading can_bus[16]): a world point seen at lidar
    position p now was at p + (the motion expressed in the current frame), so the previous BEV is sampled at the
    reference point shifted by that much (normalised by the BEV's extent): forward motion shifts +y, motion to
    the left (-x in the lidar frame, x right) shifts -x, whatever the heading."""
    import math

    from echop.model.bev_encoder import BEVEncoder
    from echop.model.echop import PC_RANGE

    enc = BEVEncoder(dim=16, bev_h=4, bev_w=4, pc_range=PC_RANGE, layers=1, heads=2, ffn=32, tsa_points=2, sca_points=4,
                     num_z=2, num_cams=2)
    x0, y0, _, x1, y1, _ = PC_RANGE
    for yaw in (0.0, 0.7, -2.5, math.pi):
        for direction, d, expected in ((0.0, 3.0, (0.0, 3.0 / (y1 - y0))), (math.pi / 2, 2.0, (-2.0 / (x1 - x0), 0.0))):
            can = torch.zeros(1, 18)
            can[0, 0], can[0, 1] = d * math.cos(yaw + direction), d * math.sin(yaw + direction)
            can[0, 16] = yaw
            torch.testing.assert_close(enc.ego_shift(can)[0], torch.tensor(expected), atol=1e-5, rtol=0)


def test_the_gpu_benchmark_runs_on_a_cpu_only_machine(capsys):
    """Without CUDA it says what it skipped and runs its code at the tiny preset on the CPU."""
    import json

    from benchmarks import bench_gpu

    if torch.cuda.is_available():
        pytest.skip("a CUDA machine runs the real benchmark")
    result = bench_gpu.main(["--iters", "1"])
    assert json.loads(capsys.readouterr().out) == result and not result["cuda"] and "no CUDA" in result["skipped"]
    smoke = result["cpu_smoke"]
    assert set(smoke["inference"]) == {"fp32_gather", "fp32_reference", "bf16_gather", "bf16_reference"}
    assert all(v["ms_per_iter"] > 0 for v in smoke["inference"].values())
    assert smoke["train_step"]["fp32_cfc_on_over_off"] > 0 and smoke["train_step"]["bf16_cfc_on"]["ms_per_iter"] > 0


def test_the_encoders_fast_paths_match_the_reference(monkeypatch):
    """Inference (visible pairs), training (padded rebatching, TapSum's backward) and the
    export path (all queries, grid_sample) give the reference's BEV (grid_sample, padded) with the nuScenes rig,
    whose cameras see different numbers of cells, with and without a previous BEV."""
    from benchmarks.bench_model import nuscenes_batch

    torch.manual_seed(0)
    model = build("tiny").eval()
    enc = model.encoder
    batch = nuscenes_batch(model.cfg, B=2)
    img, l2i, can = batch["img"][:, -1], batch["lidar2img"][:, -1], torch.randn(2, 18)
    counts = enc.pillars_in_cameras(l2i, img.shape[-2:])[1].sum(-1)[0]
    assert counts.min() < 0.6 * counts.max()  # cameras see different numbers of cells: padding matters
    feats = model.backbone(img).detach()
    prev = torch.randn(2, 256, 128)
    for p in (None, prev):
        enc.set_attention_impl("reference")
        with torch.no_grad():
            ref = enc(feats, l2i, can, img.shape[-2:], p)
        enc.set_attention_impl("auto")
        with torch.no_grad():
            fast = enc(feats, l2i, can, img.shape[-2:], p)
        with torch.enable_grad():
            train_path = enc(feats.requires_grad_(True), l2i, can, img.shape[-2:], p).detach()
        with torch.no_grad(), monkeypatch.context() as patch:  # what an export trace runs: static shapes
            patch.setattr("echop.model.bev_encoder.exporting", lambda: True)
            patch.setattr("echop.model.deformable_attention.exporting", lambda: True)
            exported = enc(feats.detach(), l2i, can, img.shape[-2:], p)
        for name, out in (("inference", fast), ("training", train_path), ("trace", exported)):
            torch.testing.assert_close(out, ref, atol=1e-5, rtol=0, msg=name)
