"""KPConv against the paper's formula, gradients (float64 gradcheck), pooling, upsampling, kernel points."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.func import functional_call

from sogm.model.kpconv import DeformableKPConv, KPConv, kernel_points, max_pool, nearest_upsample, radius_neighbors
from sogm.model.kpconv.kernel_dispositions import SHIPPED_DIR, optimise_kernel_points

pytestmark = pytest.mark.usefixtures("one_torch_thread")



def cloud(n_q=40, n_s=90, seed=0, dtype=torch.float32, channels=5):
    gen = torch.Generator().manual_seed(seed)
    s_pts = (torch.rand(n_s, 3, generator=gen) * 0.6).to(dtype)
    q_pts = (torch.rand(n_q, 3, generator=gen) * 0.6).to(dtype)
    nb = radius_neighbors(q_pts, s_pts, torch.tensor([n_q]), torch.tensor([n_s]), 0.25, 20)
    x = torch.randn(n_s, channels, generator=gen, dtype=dtype)
    return q_pts, s_pts, nb, x


def paper_kpconv(q_pts, s_pts, nb, x, kpoints, weight, extent, kind):
    """out_i = sum_{j in N(i)} sum_k h(|(x_j - x_i) - kp_k|) W_k f_j, with an explicit (M, H, K, 3) tensor."""
    valid = nb < len(s_pts)
    idx = nb.clamp(max=len(s_pts) - 1)
    rel = s_pts[idx] - q_pts[:, None, :]  # (M, H, 3)
    if kpoints.dim() == 2:
        kpoints = kpoints[None].expand(len(q_pts), -1, -1)
    dist = (rel[:, :, None, :] - kpoints[:, None, :, :]).norm(dim=-1)  # (M, H, K)
    h = (1 - dist / extent).clamp(min=0) if kind == "linear" else torch.exp(-dist**2 / (2 * extent**2))
    h = h * valid[:, :, None]
    return torch.einsum("mhk,mhc,kco->mo", h, x[idx], weight)


# 16 input channels: the sparse path's per-kernel-point weight products (fewer channels: one dense product)
@pytest.mark.parametrize("kind,sparse,channels", [("linear", True, 5), ("linear", True, 16), ("linear", False, 5),
                                                  ("gaussian", False, 5)])
def test_kpconv_equals_the_paper_formula(kind, sparse, channels):
    q_pts, s_pts, nb, x = cloud(channels=channels)
    conv = KPConv(channels, 7, radius=0.25, kp_extent=0.12, influence=kind, sparse=sparse)
    want = paper_kpconv(q_pts, s_pts, nb, x, conv.kernel_points, conv.weight, 0.12, kind)
    torch.testing.assert_close(conv(q_pts, s_pts, nb, x), want, rtol=1e-4, atol=1e-5)
    assert want.abs().max() > 0.1  # the neighbourhoods really reach the kernel points


def test_deformable_equals_the_paper_formula_with_its_moved_kernel_points():
    q_pts, s_pts, nb, x = cloud(seed=1)
    conv = DeformableKPConv(5, 4, radius=0.25, kp_extent=0.12)
    rigid = KPConv(5, 4, radius=0.25, kp_extent=0.12)
    rigid.weight.data.copy_(conv.weight.data)
    torch.testing.assert_close(conv(q_pts, s_pts, nb, x), rigid(q_pts, s_pts, nb, x))  # zero offsets at start
    torch.nn.init.normal_(conv.offset_conv.weight, std=0.3)
    offsets = (conv.offset_conv(q_pts, s_pts, nb, x) + conv.offset_bias).view(len(q_pts), 15, 3)
    moved = conv.kernel_points[None] + offsets * 0.12
    want = paper_kpconv(q_pts, s_pts, nb, x, moved, conv.weight, 0.12, "linear")
    torch.testing.assert_close(conv(q_pts, s_pts, nb, x), want, rtol=1e-4, atol=1e-5)


@pytest.fixture
def tmp_cache(tmp_path, monkeypatch):
    """Kernel dispositions that are not shipped get generated into a temporary cache."""
    monkeypatch.setenv("SOGM_CACHE", str(tmp_path))
    return tmp_path


@pytest.mark.parametrize("kind,sparse,channels", [("linear", True, 2), ("linear", True, 16), ("gaussian", False, 2)])
def test_gradcheck_float64(kind, sparse, channels, tmp_cache):
    q_pts, s_pts, nb, x = cloud(n_q=12, n_s=30, seed=2, dtype=torch.float64, channels=channels)
    x = x.requires_grad_(True)
    conv = KPConv(channels, 3, radius=0.25, kp_extent=0.15, num_kernel_points=5, influence=kind,
                  sparse=sparse).double()
    weight = conv.weight.detach().clone().requires_grad_(True)
    run = lambda f, w: functional_call(conv, {"weight": w}, (q_pts, s_pts, nb, f))  # noqa: E731
    assert torch.autograd.gradcheck(run, (x, weight))


def test_gradcheck_deformable_offsets_float64(tmp_cache):
    q_pts, s_pts, nb, x = cloud(n_q=10, n_s=30, seed=3, dtype=torch.float64)
    x = x[:, :2].clone().requires_grad_(True)
    conv = DeformableKPConv(2, 2, radius=0.25, kp_extent=0.15, num_kernel_points=5, influence="gaussian").double()
    torch.nn.init.normal_(conv.offset_conv.weight, std=0.5)
    offset_weight = conv.offset_conv.weight.detach().clone().requires_grad_(True)
    run = lambda f, w: functional_call(conv, {"offset_conv.weight": w}, (q_pts, s_pts, nb, f))  # noqa: E731
    assert torch.autograd.gradcheck(run, (x, offset_weight))  # offsets train through the influences


def test_kpconv_is_invariant_to_support_order_and_translation():
    q_pts, s_pts, nb, x = cloud(seed=4)
    conv = KPConv(5, 6, radius=0.25, kp_extent=0.12)
    ref = conv(q_pts, s_pts, nb, x)
    perm = torch.randperm(len(s_pts), generator=torch.Generator().manual_seed(0))
    inverse = torch.empty_like(perm)
    inverse[perm] = torch.arange(len(perm))
    nb_perm = torch.where(nb < len(s_pts), inverse[nb.clamp(max=len(s_pts) - 1)], nb)
    torch.testing.assert_close(conv(q_pts, s_pts[perm], nb_perm, x[perm]), ref, rtol=1e-5, atol=1e-6)
    shift = torch.tensor([3.0, -2.0, 0.5])
    torch.testing.assert_close(conv(q_pts + shift, s_pts + shift, nb, x), ref, rtol=1e-4, atol=1e-5)


def test_max_pool_ignores_shadow_and_upsample_copies_nearest():
    x = torch.tensor([[1.0, -5.0], [-2.0, -1.0], [3.0, -7.0]])
    nb = torch.tensor([[0, 1, 3], [2, 3, 3], [3, 3, 3]])
    assert max_pool(x, nb).tolist() == [[1.0, -1.0], [3.0, -7.0], [0.0, 0.0]]
    up = torch.tensor([[2], [3], [0]])
    assert nearest_upsample(x, up).tolist() == [[3.0, -7.0], [0.0, 0.0], [1.0, -5.0]]


def test_kernel_points_are_deterministic_shipped_and_spread(tmp_cache):
    kp = kernel_points(15)
    assert kp.shape == (15, 3) and torch.equal(kp[0], torch.zeros(3))
    torch.testing.assert_close(kp[1:].norm(dim=1), torch.full((14,), 0.66))
    np.testing.assert_array_equal(np.load(SHIPPED_DIR / "k15_d3.npy"), optimise_kernel_points(15, 3))
    gaps = torch.cdist(kp, kp) + torch.eye(15)
    assert gaps.min() > 0.5  # repulsion spread them (0.66-shell, 14 points)
    kp2 = kernel_points(6, dimension=2)
    assert kp2.shape == (6, 2) and torch.equal(kp2, kernel_points(6, dimension=2))


def test_upsample_unary_block_equals_upsample_concat_unary():
    from sogm.model.kpconv import Pyramid, UnaryBlock, UpsampleUnaryBlock

    gen = torch.Generator().manual_seed(6)
    coarse, skip = torch.randn(7, 4, generator=gen), torch.randn(20, 3, generator=gen)
    up = torch.randint(0, 8, (20, 1), generator=gen)  # index 7 is the shadow
    pyr = Pyramid(upsamples=[up])
    block = UpsampleUnaryBlock(4, 3, 5, layer=0)
    unary = UnaryBlock(7, 5)
    unary.linear.weight.data.copy_(torch.cat([block.coarse.weight, block.skip.weight], 1))
    want = unary(torch.cat([nearest_upsample(coarse, up), skip], 1))
    torch.testing.assert_close(block(coarse, skip, pyr), want)


def test_max_pool_gradcheck_float64():
    gen = torch.Generator().manual_seed(7)
    x = torch.randn(9, 4, generator=gen, dtype=torch.float64, requires_grad=True)
    nb = torch.randint(0, 10, (6, 5), generator=gen)  # 9 is the shadow
    assert torch.autograd.gradcheck(lambda f: max_pool(f, nb), (x,))
