"""The 2D half of the network: projection, U-Net, propagation, SOGMNet shapes, the loss and the configs."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from types import SimpleNamespace

import pytest
import torch
from torch import nn

from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.model import SOGMConfig, SOGMLoss, SOGMNet, UNet2D, merged_target, preset, project_max, propagation_mask
from sogm.model.config import LossConfig, Net2DConfig
from sogm.model.unet import fold_batchnorm

GRID = GridConfig(radius=1.0, n_future=4)  # 11 x 11 cells, 5 steps


pytestmark = pytest.mark.usefixtures("one_torch_thread")


class PointMLP(nn.Module):
    """Test fixture with the KP-FCNN forward contract: a per-point MLP over features and coordinates."""

    def __init__(self, c_in: int = 3, out_channels: int = 8, num_classes: int = 4):
        super().__init__()
        self.out_channels = out_channels
        self.mlp = nn.Sequential(nn.Linear(c_in + 3, out_channels), nn.LeakyReLU(0.1))
        self.head = nn.Linear(out_channels, num_classes)

    def forward(self, features, pyramid):
        x = self.mlp(torch.cat([features, pyramid.points[0]], 1))
        return x, self.head(x)


def tiny_config(**net2d) -> SOGMConfig:
    n2 = dict(channels=(8, 8, 16), prop_channels=8, prop_blocks=1, bottleneck_ratio=2) | net2d
    return SOGMConfig(preset="test", grid=GRID, net2d=Net2DConfig(**n2))


def random_batch(n=(40, 30), seed=0):
    g = torch.Generator().manual_seed(seed)
    lengths = torch.tensor(n)
    pts = (torch.rand(int(lengths.sum()), 3, generator=g) - 0.5) * 2 * GRID.half_extent * 1.2
    feats = nn.functional.one_hot(torch.randint(0, 3, (len(pts),), generator=g), 3).float()
    return feats, SimpleNamespace(points=[pts], lengths=[lengths])


def test_projection_max_per_cell_and_batch():
    dl, h = GRID.dl, GRID.size
    pts = torch.tensor([[0.0, 0.0, 0], [0.01, -0.01, 1], [dl, 2 * dl, 0], [5.0, 0, 0], [0.0, 0.0, 0]])
    feats = torch.tensor([[-3.0, 1.0], [-2.0, 0.5], [4.0, 4.0], [9.0, 9.0], [7.0, -1.0]], requires_grad=True)
    out = project_max(feats, pts, torch.tensor([4, 1]), GRID)
    assert out.shape == (2, 2, h, h)
    c = h // 2
    # sample 0: centre cell holds the max of points 0 and 1 (negative maxima survive); (r, c) = (y, x) cells
    assert out[0, :, c, c].tolist() == [-2.0, 1.0]
    assert out[0, :, c + 2, c + 1].tolist() == [4.0, 4.0]
    # point 3 is outside the grid and dropped; sample 1 has only point 4
    assert out[1, :, c, c].tolist() == [7.0, -1.0]
    assert (out != 0).sum() == 6
    out.sum().backward()
    # the gradient goes to the arg-max point of each cell and channel only
    assert feats.grad.tolist() == [[0, 1], [1, 0], [1, 1], [0, 0], [1, 1]]


def test_unet_keeps_odd_sizes_and_folds_batchnorm():
    net = UNet2D(5, (8, 12, 16), blocks=2, ratio=2)
    assert net(torch.randn(2, 5, 95, 95)).shape == (2, 8, 95, 95)
    x = torch.randn(1, 5, 11, 11)
    net(x)  # one training step of BatchNorm statistics, so that folding has something to fold
    net.eval()
    with torch.no_grad():
        ref = net(x)
        folded = fold_batchnorm(copy.deepcopy(net))
        assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
        assert ref.shape == (1, 8, 11, 11) and torch.allclose(folded(x), ref, atol=1e-5)


@pytest.mark.parametrize("shared,per_step_norm", [(False, False), (True, False), (True, True)])
def test_sogmnet_shapes_and_gradients(shared, per_step_norm):
    torch.manual_seed(0)
    net = SOGMNet(tiny_config(shared_propagation=shared, per_step_norm=per_step_norm), backbone=PointMLP())
    feats, pyr = random_batch()
    out = net(feats, pyr)
    h = GRID.size
    assert out.sogm.shape == (2, GRID.n_steps, 3, h, h)
    assert out.merged.shape == (2, 3, h, h)
    assert out.logits3d.shape == (len(feats), 4)
    blocks = net.propagation.blocks
    assert len(blocks) == (1 if shared and not per_step_norm else GRID.n_future)
    assert len(net.propagation.heads) == GRID.n_future
    if per_step_norm:  # convs shared (one Parameter), BatchNorms per step
        assert blocks[0][0].conv[0].weight is blocks[-1][0].conv[0].weight
        assert blocks[0][0].conv[1] is not blocks[-1][0].conv[1]
        n_conv = sum(p.numel() for p in blocks[0].parameters() if p.dim() == 4)
        n_all = sum(p.numel() for p in net.propagation.blocks.parameters())  # deduplicated by torch
        n_bn = sum(p.numel() for p in blocks[0].parameters() if p.dim() == 1)
        assert n_all == n_conv + GRID.n_future * n_bn
    out.sogm[:, -1].sum().backward()
    assert net.backbone.mlp[0].weight.grad.abs().sum() > 0  # the last horizon reaches the 3D backbone


@pytest.mark.parametrize("norm", ["group", "none"])
def test_norms_without_running_statistics_agree_in_train_and_eval(norm):
    torch.manual_seed(0)
    net = SOGMNet(tiny_config(norm=norm, shared_propagation=True, per_step_norm=True), backbone=PointMLP())
    assert not any(isinstance(m, nn.BatchNorm2d) for m in net.modules())
    feats, pyr = random_batch()
    train_out = net(feats, pyr).sogm
    with torch.no_grad():
        assert torch.allclose(net.eval()(feats, pyr).sogm, train_out, atol=1e-5)
    assert len(net.propagation.blocks) == 1  # nothing per step to keep apart: one shared block
    with pytest.raises(ValueError, match="unknown norm"):
        tiny_config(norm="layer") and SOGMNet(tiny_config(norm="layer"), backbone=PointMLP())


def test_advection_carries_content_along_its_flow():
    from sogm.model.propagation import MAX_FLOW, Propagation, advect, identity_grid

    x = torch.zeros(1, 3, 9, 11)
    x[0, 2, 4, 3] = 1.0
    x[0, 0] = math.atanh(2.0 / MAX_FLOW)  # 2 cells per step towards +x (columns), 0 in y
    for step in range(1, 3):
        x = advect(x, identity_grid(x))
        assert (x[0, 2] > 0.99).nonzero().tolist() == [[4, 3 + 2 * step]]  # the flow travels with the content
    assert torch.allclose(x[0, 2].sum(), torch.tensor(1.0))
    x[0, 0] = -math.atanh(2.0 / MAX_FLOW)  # the same speed the other way round moves as far
    for step in range(1, 3):
        x = advect(x, identity_grid(x))
        assert (x[0, 2] > 0.99).nonzero().tolist() == [[4, 7 - 2 * step]]
    # the propagation moves the dynamic probability along the field: a person 2 cells per step to the right
    prop = Propagation(4, steps=3, blocks=1, advect=True, norm="none")
    x0 = torch.zeros(1, 7, 9, 11)
    x0[0, 0] = math.atanh(2.0 / MAX_FLOW)
    x0[0, 2] = 30.0  # all of it moves
    init = torch.full((1, 3, 9, 11), -8.0)
    init[0, 0, 1, 1] = 3.0  # a wall cell
    init[0, 2, 4, 3] = 4.0  # a person
    with torch.no_grad():
        out = prop(x0, init)
    for step in range(1, 4):
        dyn = torch.sigmoid(out[0, step - 1, 2])
        assert (dyn == dyn.max()).nonzero().tolist() == [[4, 3 + 2 * step]]
        assert dyn.max() <= torch.sigmoid(torch.tensor(4.0))  # probability is moved and spread, never created
    assert torch.equal(out[0, :, :2], init[0, :2].expand(3, -1, -1, -1))  # static channels repeat t = 0
    x0[0, 2] = -30.0  # none of it moves: the present stays where it is
    with torch.no_grad():
        out = prop(x0, init)
    assert (out[0, -1, 2] == out[0, -1, 2].max()).nonzero().tolist() == [[4, 3]]
    # a state on a coarser grid (latency) steers the same full-resolution transport
    coarse = Propagation(4, steps=3, blocks=1, advect=True, norm="none", state_stride=2)
    x0[0, 2] = 30.0
    with torch.no_grad():
        out = coarse(x0, init)
    assert [(out[0, s - 1, 2] == out[0, s - 1, 2].max()).nonzero().tolist() for s in (1, 2, 3)] == [
        [[4, 5]], [[4, 7]], [[4, 9]]]
    with pytest.raises(ValueError, match="advect"):
        Propagation(4, steps=3, state_stride=2)
    with pytest.raises(ValueError, match="advect"):
        Propagation(4, steps=3, keep_present=True)
    torch.manual_seed(0)
    net = SOGMNet(tiny_config(advect=True), backbone=PointMLP())
    feats, pyr = random_batch()
    sogm = net(feats, pyr).sogm
    sogm[:, -1].sum().backward()
    assert net.flow_head.weight.grad.abs().sum() > 0 and net.propagation.heads[-1].weight.grad.abs().sum() > 0
    # the future's dynamic loss leaves the present's dynamic head alone (the static channels repeat it, and train it)
    assert net.init_head.weight.grad[-1].abs().sum() == 0 and net.init_head.weight.grad[0].abs().sum() > 0
    coarse = SOGMNet(tiny_config(advect=True, prop_stride=2), backbone=PointMLP())  # 11 x 11 grid, 6 x 6 state
    coarse(feats, pyr).sogm[:, -1].sum().backward()
    assert coarse.propagation.heads[-1].weight.grad.abs().sum() > 0


def test_keep_present_adds_what_moves_to_the_present():
    from sogm.model.propagation import KEEP_BIAS, MAX_FLOW, Propagation

    prop = Propagation(4, steps=3, blocks=1, advect=True, norm="none", keep_present=True)
    x0 = torch.zeros(1, 7, 9, 11)
    x0[0, 0] = math.atanh(2.0 / MAX_FLOW)  # 2 cells per step to the right
    x0[0, 2] = 30.0  # all of the moving share moves
    init = torch.full((1, 3, 9, 11), -8.0)
    init[0, 2, 4, 3] = 4.0  # a person, p0 = sigmoid(4)
    p0, keep = torch.sigmoid(torch.tensor(4.0)), torch.sigmoid(torch.tensor(KEEP_BIAS))
    with torch.no_grad():
        dyn = torch.sigmoid(prop(x0, init)[0, :, 2])
    for step in range(1, 4):
        # the present stays whole (times the keep rate), although everything that moves has left it
        assert torch.isclose(dyn[step - 1, 4, 3], p0 * keep, atol=1e-4)
        assert dyn[step - 1, 4, 3 + 2 * step] > 0.5 * p0  # and the moving share arrives where the field says
        assert dyn[step - 1].max() <= p0 + 1e-6  # nothing is likelier than the present it came from
    # the keep rate is learnt per cell and step: a head that drops it empties the present cell
    with torch.no_grad():
        for head in prop.heads:
            head.bias[3] = -30.0
        x0[0, 2] = -30.0  # and nothing moves
        dyn = torch.sigmoid(prop(x0, init)[0, :, 2])
    assert dyn[:, 4, 3].max() < 1e-3


def test_keep_by_speed_fades_a_walkers_present_and_keeps_a_standing_one():
    from sogm.model.propagation import KEEP_BIAS, MAX_FLOW, SPEED_FADE_INIT, Propagation

    with pytest.raises(ValueError, match="keep_present"):
        Propagation(4, steps=3, advect=True, keep_by_speed=True)
    prop = Propagation(4, steps=3, blocks=1, advect=True, norm="none", keep_present=True, keep_by_speed=True)
    x0 = torch.zeros(1, 7, 9, 11)
    x0[0, 0, :, :6] = math.atanh(2.0 / MAX_FLOW)  # the left half walks, 2 cells per step to the right
    x0[0, 2] = -30.0  # nothing moves, so only the kept present is left
    init = torch.full((1, 3, 9, 11), -8.0)
    init[0, 2, 4, 2] = init[0, 2, 4, 8] = 4.0  # a walker and someone standing, p0 = sigmoid(4)
    p0, keep = torch.sigmoid(torch.tensor(4.0)), torch.sigmoid(torch.tensor(KEEP_BIAS))
    x0.requires_grad_(True)
    dyn = torch.sigmoid(prop(x0, init)[0, :, 2])
    for step in range(1, 4):
        assert torch.isclose(dyn[step - 1, 4, 8], p0 * keep, atol=1e-4)  # standing: kept as without the fade
        walker = p0 * keep * math.exp(-SPEED_FADE_INIT * 2.0 * step)
        assert torch.isclose(dyn[step - 1, 4, 2], walker, atol=1e-4)
    # the rate is learnt: a loss that wants the walker's old cell empty raises it, and leaves the field alone
    torch.nn.functional.binary_cross_entropy(dyn[:, 4, 2], torch.zeros(3)).backward()
    assert prop.speed_fade.grad < 0
    assert x0.grad[0, :2].abs().max() < 1e-9


def test_gradients_stay_bounded_over_40_steps_of_a_sharp_field():
    # a field that flips between +-3 cells per step from one cell to the next, as at a person's edge: reading the
    # field and state at positions the field itself sets compounds its spatial derivative over 40 steps (gradient
    # norms of 1e15 and inf here before; 1e7 in runB1's training), which the clip turns into steps that learn nothing
    from sogm.model.propagation import MAX_FLOW, Propagation

    for seed in range(3):
        torch.manual_seed(seed)
        prop = Propagation(8, steps=40, blocks=1, shared=True, per_step_norm=True, advect=True, keep_present=True,
                           keep_by_speed=True)
        for head in prop.heads:
            nn.init.normal_(head.weight, std=0.3)  # trained heads turn the field and change the rates
        x0 = torch.randn(2, 11, 32, 32)
        x0[:, :2] = MAX_FLOW * torch.sign(torch.randn(2, 2, 32, 32))
        x0.requires_grad_(True)
        out = prop(x0, torch.randn(2, 3, 32, 32))
        target = (torch.rand_like(out) < 0.05).float()
        torch.nn.functional.binary_cross_entropy_with_logits(out, target, pos_weight=torch.tensor(20.0)).backward()
        norm = torch.cat([p.grad.flatten() for p in prop.parameters() if p.grad is not None]).norm()
        assert torch.isfinite(norm) and norm < 1e3, (seed, float(norm))
        assert x0.grad[:, :2].abs().sum() > 0  # the field still learns, through where the mass lands


def test_occupancy_input_reaches_the_grid():
    torch.manual_seed(0)
    net = SOGMNet(tiny_config(occupancy_input=True), backbone=PointMLP()).eval()
    feats, pyr = random_batch()
    h = GRID.size
    occ = torch.zeros(2, 3, h, h)
    with pytest.raises(ValueError, match="occupancy"):
        net(feats, pyr)
    with torch.no_grad():
        base = net(feats, pyr, occ).sogm
        occ[1, 2, 5, 5] = 2.0
        moved = net(feats, pyr, occ).sogm
    assert torch.equal(moved[0], base[0]) and not torch.allclose(moved[1], base[1])


def test_merged_target_and_mask():
    sogm = torch.zeros(1, 3, 3, 4, 4)
    sogm[0, :, 0, 0, 0] = 1.0  # permanent
    sogm[0, 1, 2, 1, 1] = 0.3  # dynamic at step 1
    sogm[0, 2, 2, 2, 2] = 0.5  # dynamic at step 2, which is past the end of the log
    valid = torch.tensor([[True, True, False]])
    m = merged_target(sogm, valid)
    assert m[0, 0, 0, 0] == 1 and m[0, 2, 1, 1] == 0.3 and m[0, 2, 2, 2] == 0

    cfg = LossConfig(neg_ratio=0.5)
    target = torch.zeros(4, 5, 3, 40, 40)
    target[:, :, :, :10, :10] = 1.0  # 100 positives per plane
    logits = torch.full_like(target, -10.0)
    logits[:, :, :, 30, 30] = 5.0  # one predicted positive per plane
    mask = propagation_mask(logits, target, cfg, torch.Generator().manual_seed(0))
    assert mask[..., :10, :10].all() and mask[..., 30, 30].all()
    n_neg = mask.sum() - (target > 0).sum() - 4 * 5 * 3
    assert abs(n_neg.item() / (0.5 * (target > 0).sum().item()) - 1) < 0.1


def test_loss_terms_weights_and_ignore():
    torch.manual_seed(0)
    net = SOGMNet(tiny_config(), backbone=PointMLP())
    feats, pyr = random_batch()
    out = net(feats, pyr)
    h = GRID.size
    sogm = torch.zeros(2, GRID.n_steps, 3, h, h)
    sogm[:, :, 2, 3, 3] = 1.0
    valid = torch.ones(2, GRID.n_steps, dtype=torch.bool)
    labels = torch.randint(0, 5, (len(feats),))
    g = lambda: torch.Generator().manual_seed(1)  # noqa: E731
    terms = SOGMLoss(LossConfig())(out, labels, sogm, valid, g())
    assert all(torch.isfinite(v) for v in terms.values())
    no_prop = SOGMLoss(LossConfig(w_prop=0.0))(out, labels, sogm, valid, g())
    assert torch.isclose(terms["total"] - no_prop["total"], 50 * terms["bce_prop"])
    # uncertain points do not count: the 3D term is the cross-entropy over the labelled points alone
    keep = labels > 0
    expected = nn.functional.cross_entropy(out.logits3d[keep], labels[keep] - 1)
    assert torch.isclose(terms["ce3d"], expected)
    all_uncertain = SOGMLoss(LossConfig())(out, torch.zeros_like(labels), sogm, valid, g())
    assert all_uncertain["ce3d"] == 0
    # invalid future steps leave the propagation loss out
    none_valid = SOGMLoss(LossConfig())(out, labels, sogm, torch.zeros_like(valid), g())
    assert none_valid["bce_prop"] == 0
    # without the mask every valid pixel counts, positives weighted by pos_weights, as at t = 0
    cfg = LossConfig(prop_mask=False, pos_weights=(1.0, 1.0, 20.0), class_weights=(1.0, 1.0, 1.0),
                     step_weight_last=1.0)
    full = SOGMLoss(cfg)(out, labels, sogm, valid)
    logits = out.sogm[:, 1:].float()
    pw = torch.tensor(cfg.pos_weights)[:, None, None]
    expected = nn.functional.binary_cross_entropy_with_logits(logits, sogm[:, 1:], pos_weight=pw)
    assert torch.isclose(full["bce_prop"], expected)
    plain = SOGMLoss(dataclasses.replace(cfg, prop_pos_weights=(1.0, 1.0, 1.0)))(out, labels, sogm, valid)
    assert torch.isclose(plain["bce_prop"], nn.functional.binary_cross_entropy_with_logits(logits, sogm[:, 1:]))
    assert torch.isclose(plain["bce_init"], full["bce_init"])  # the present keeps its weights


def test_flow_target_refined_reads_a_walker_beside_a_bystander_at_full_speed():
    from sogm.model.losses import flow_target

    dyn = torch.zeros(1, 5, 40, 40)
    for t in range(5):
        dyn[0, t, 10:14, 8 + t:12 + t] = 1.0  # 4 x 4 walker, 1 cell per step along +x
        dyn[0, t, 18:22, 10:14] = 1.0  # a bystander 0.5 m (4 rows) away, inside the wide box
    valid = torch.ones(1, 5, dtype=torch.bool)
    walker = (slice(10, 14), slice(8, 12))
    wide, _ = flow_target(dyn, valid, steps=4, window=8)
    assert wide[0, 0][walker].mean() < 0.7  # the bystander's mass drags the wide box's shift down
    refined, mask = flow_target(dyn, valid, steps=4, window=8, refine=3, refine_window=3)
    assert mask[0][walker].all()
    assert refined[0, 0][walker].mean() > 0.95 and refined[0, 0][walker].min() > 0.9
    assert refined[0, 1][walker].abs().max() < 0.05
    assert refined[0, :, 18:22, 10:14].abs().max() < 0.1  # and the bystander (nearly) stands


def test_flow_target_reads_each_persons_motion_off_the_future():
    from sogm.model.losses import flow_target

    dyn = torch.zeros(1, 9, 30, 40)
    for t in range(9):
        dyn[0, t, 5:7, 4 + t:6 + t] = 1.0  # 2 x 2 person, 1 cell per step along +x (columns)
        dyn[0, t, 20 + t // 2, 30] = 0.5  # another, half a cell per step along +y (rows), far from the first
    valid = torch.ones(1, 9, dtype=torch.bool)
    flow, mask = flow_target(dyn, valid, steps=4, window=6)
    assert mask.sum() == 5 and mask[0, 5:7, 4:6].all() and mask[0, 20, 30]  # where people are at t = 0
    assert torch.allclose(flow[0, :, 5:7, 4:6], torch.tensor([1.0, 0.0])[:, None, None].expand(2, 2, 2))
    assert torch.allclose(flow[0, :, 20, 30], torch.tensor([0.0, 0.5]))
    valid[0, 4] = False  # no target where the future frame is missing
    assert flow_target(dyn, valid, 4, 6)[1].sum() == 0
    # the loss term trains the t = 0 field towards it, and only with advect
    torch.manual_seed(0)
    net = SOGMNet(tiny_config(advect=True), backbone=PointMLP())
    feats, pyr = random_batch()
    out = net(feats, pyr)
    h = GRID.size
    sogm = torch.zeros(2, GRID.n_steps, 3, h, h)
    for t in range(GRID.n_steps):
        sogm[:, t, 2, 5, 2 + t] = 1.0
    labels = torch.randint(1, 5, (len(feats),))
    valid = torch.ones(2, GRID.n_steps, dtype=torch.bool)
    terms = SOGMLoss(LossConfig(w_flow=1.0, flow_steps=2, flow_window=3))(out, labels, sogm, valid)
    assert terms["flow"] > 0  # the untrained field is at rest, the person walks at 1 cell per step
    terms["total"].backward()
    assert net.flow_head.weight.grad[:2].abs().sum() > 0
    assert SOGMLoss(LossConfig())(out, labels, sogm, valid)["flow"] == 0  # off by default


def test_tiny_net_fits_one_sample():
    """The whole stack learns: a moving blob's future is fitted on one sample."""
    torch.manual_seed(0)
    net = SOGMNet(tiny_config(), backbone=PointMLP())
    feats, pyr = random_batch((60, 60))
    h = GRID.size
    sogm = torch.zeros(2, GRID.n_steps, 3, h, h)
    for t in range(GRID.n_steps):
        sogm[:, t, 2, 5, 2 + t] = 1.0
    sogm[:, :, 0, 0, :] = 1.0
    valid = torch.ones(2, GRID.n_steps, dtype=torch.bool)
    labels = torch.randint(1, 5, (len(feats),))
    loss_fn = SOGMLoss(LossConfig())
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    first = None
    for step in range(60):
        terms = loss_fn(net(feats, pyr), labels, sogm, valid, torch.Generator().manual_seed(step))
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        first = first if first is not None else terms["total"].item()
    assert terms["total"].item() < 0.2 * first
    with torch.no_grad():  # train-mode BatchNorm: 60 steps are too few for running stats at momentum 0.02
        p = torch.sigmoid(net(feats, pyr).sogm)
    assert p[0, 3, 2, 5, 5] > 0.5 and p[0, 3, 2, 5, 9] < 0.5


def test_config_presets_round_trip():
    for name in ("paper", "small"):
        c = preset(name)
        assert SOGMConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c
    p = preset("paper")
    assert p.net2d.channels == (128, 256, 512) and p.backbone.first_features == 128 and not p.net2d.shared_propagation
    assert p.train.momentum == 0.98 and p.loss.w_prop == 50
    with pytest.raises(SogmError):
        preset("huge")
    with pytest.raises(SogmError, match="bogus"):
        SOGMConfig.from_dict({"train": {"bogus": 1}})
    assert preset("small").replace(train={"epochs": 3}).train.epochs == 3
    # occupancy history: steps before the input window, read through the occupancy input; errors name the file
    history = preset("small").replace(grid={"history_steps": (10, 5)})
    assert history.grid.window_steps == (10, 5, 2, 1, 0)
    for bad, why in (({"grid": {"history_steps": [2]}}, "before the input window"),
                     ({"grid": {"history_steps": [5, 5]}}, "distinct"),
                     ({"grid": {"history_steps": [5]}, "net2d": {"occupancy_input": False}}, "occupancy_input"),
                     ({"grid": {"track_velocity": True}, "net2d": {"occupancy_input": False}}, "occupancy_input")):
        with pytest.raises(SogmError, match=why) as e:
            SOGMConfig.from_dict(bad, "cfg.json")
        assert "cfg.json" in str(e.value)


def test_the_spread_mixes_each_cell_with_its_3x3_mean_zero_padded():
    import torch.nn.functional as F

    from sogm.model.propagation import box_mean3, spread

    x = torch.rand(2, 1, 9, 11, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(box_mean3(x), F.avg_pool2d(x, 3, stride=1, padding=1), atol=1e-6)
    one = torch.zeros(1, 1, 5, 5)
    one[0, 0, 2, 2] = 1.0
    out = spread(one, torch.full_like(one, 0.9))
    assert out[0, 0, 2, 2] == pytest.approx(0.1 + 0.9 / 9) and out.sum() == pytest.approx(1.0)


def test_splat_shares_each_cells_mass_bilinearly_where_it_lands_and_drops_what_leaves():
    from sogm.model.propagation import splat

    g = torch.Generator().manual_seed(0)
    b, h, w = 2, 5, 7
    prob = torch.rand(b, 1, h, w, generator=g)
    flow = (torch.rand(b, 2, h, w, generator=g) - 0.5) * 8  # up to 4 cells: many land outside
    flow[0, :, 2, 3] = torch.tensor([1.0, -1.0])  # exactly on a cell centre
    ref = torch.zeros(b, 1, h, w, dtype=torch.float64)
    for i in range(b):
        for r in range(h):
            for c in range(w):
                x, y = c + float(flow[i, 0, r, c]), r + float(flow[i, 1, r, c])
                x0, y0 = math.floor(x), math.floor(y)
                for cx, cy in ((x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)):
                    if 0 <= cx < w and 0 <= cy < h:
                        ref[i, 0, cy, cx] += float(prob[i, 0, r, c]) * (1 - abs(x - cx)) * (1 - abs(y - cy))
    out = splat(prob, flow)
    assert out.shape == prob.shape
    assert torch.allclose(out.double(), ref, atol=1e-5)
    assert out.sum() < prob.sum() - 1  # what left the grid is gone
    still = splat(prob, torch.zeros(b, 2, h, w))
    assert torch.allclose(still, prob)  # no flow: everything stays
