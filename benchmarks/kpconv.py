"""Benchmark sogm.model.kpconv: neighbour search vs scipy cKDTree, subsampling vs Open3D, pyramid build, and the
default 5-level KP-FCNN forward / forward+backward on a synthetic indoor lidar scan (~40k points at layer 0).

    .venv/bin/python benchmarks/kpconv.py [--threads 2] [--device cpu|cuda] [--repeats 5] [--default-malloc]

Every figure is the best of --repeats runs (the machine may be shared); ratios compare runs of the same call.
The process keeps freed memory mapped (sogm.core.allocator.retain_freed_memory), as `sogm train` and the Predictor
do; --default-malloc measures under glibc's defaults instead (both sides of every ratio run under the same).
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np
import torch
from scipy.spatial import cKDTree

from sogm.core.allocator import retain_freed_memory
from sogm.model.kpconv import KPFCNN, build_pyramid, grid_subsample, neighbor_limits_from_data, radius_neighbors

FIRST_DL, CONV_RADIUS, NUM_LAYERS = 0.12, 2.5, 5


def indoor_scan(seed: int = 0, frames: int = 3, rings: int = 80, azimuths: int = 2048, max_range: float = 16.0):
    """Merged frames of a rotating lidar (rings over +-22.5 deg, 0.6 m high, moving 0.1 m per frame) in a
    40 x 28 x 4 m hall with 80 boxes (furniture, pillars); 1 cm range noise. Returns (N, 3) float32."""
    rng = np.random.default_rng(seed)
    room_lo, room_hi = np.array([-20.0, -14.0, 0.0]), np.array([20.0, 14.0, 4.0])
    n_box = 80
    centre = rng.uniform(room_lo[:2] + 1, room_hi[:2] - 1, (n_box, 2))
    size = np.c_[rng.uniform(0.3, 1.5, (n_box, 2)), rng.uniform(0.4, 2.0, n_box)]
    lo = np.c_[centre - size[:, :2] / 2, np.zeros(n_box)]
    hi = np.c_[centre + size[:, :2] / 2, size[:, 2]]
    clouds = []
    for f in range(frames):
        origin = np.array([0.1 * f, 0.0, 0.6])
        el = np.deg2rad(np.linspace(-22.5, 22.5, rings))
        az = np.linspace(-np.pi, np.pi, azimuths, endpoint=False) + 0.001 * f
        e, a = np.meshgrid(el, az, indexing="ij")
        d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
        inv = 1.0 / np.where(np.abs(d) < 1e-9, 1e-9, d)
        t_room = np.min(np.maximum((room_lo - origin) * inv, (room_hi - origin) * inv), axis=1)
        t_box = np.empty(len(d))
        for i in range(0, len(d), 8192):  # slab test against all boxes, in chunks of rays to bound memory
            part = inv[i:i + 8192, None]
            t1, t2 = (lo[None] - origin) * part, (hi[None] - origin) * part
            t_near, t_far = np.max(np.minimum(t1, t2), -1), np.min(np.maximum(t1, t2), -1)
            t_box[i:i + 8192] = np.where((t_far >= t_near) & (t_near > 0), t_near, np.inf).min(1)
        t = np.minimum(t_room, t_box) + rng.normal(0, 0.01, len(d))
        clouds.append((origin + d * t[:, None])[t < max_range])
    return np.concatenate(clouds).astype(np.float32)


def best_of(fn, repeats, cpu_times: list | None = None):
    """Best wall time of `repeats` runs after a warm-up; appends the matching process CPU time to cpu_times."""
    fn()  # warm-up (allocator, first-touch)
    best, best_cpu = float("inf"), 0.0
    for _ in range(repeats):
        sync()
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        sync()
        t, c = time.perf_counter() - t, time.process_time() - c
        if t < best:
            best, best_cpu = t, c
    if cpu_times is not None:
        cpu_times.append(best_cpu)
    return best, out


def sync():
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def ckdtree_neighbors(queries: np.ndarray, supports: np.ndarray, radius: float, limit: int, workers: int):
    tree = cKDTree(supports)
    _, idx = tree.query(queries, k=limit, distance_upper_bound=radius, workers=workers)
    return idx.reshape(len(queries), limit)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--skip-network", action="store_true")
    parser.add_argument("--precision", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    parser.add_argument("--default-malloc", action="store_true", help="glibc's default settings (no retain)")
    args = parser.parse_args()
    retained = not args.default_malloc and retain_freed_memory()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"device={device} threads={args.threads} torch={torch.__version__} freed memory retained={retained}")

    raw = indoor_scan()
    raw_t = torch.from_numpy(raw)
    raw_len = torch.tensor([len(raw)])

    # Subsampling: ours vs Open3D voxel_down_sample (both one barycentre per voxel), raw scan at first_dl.
    t_sub, (pts, lengths, _, _) = best_of(lambda: grid_subsample(raw_t.to(device), raw_len.to(device), FIRST_DL),
                                          args.repeats)
    line = f"grid_subsample {len(raw)} -> {len(pts)} points at {FIRST_DL} m: {t_sub * 1e3:.1f} ms"
    try:
        import open3d as o3d

        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(raw.astype(np.float64)))
        t_o3d, down = best_of(lambda: cloud.voxel_down_sample(FIRST_DL), args.repeats)
        line += (f" | open3d voxel_down_sample {t_o3d * 1e3:.1f} ms ({len(down.points)} points)"
                 f" | ratio {t_sub / t_o3d:.2f}")
    except ImportError:
        pass
    print(line)

    # Neighbour limits from this scan (90th percentile), then every neighbour search of the pyramid vs cKDTree.
    limits = neighbor_limits_from_data([(pts, lengths)], NUM_LAYERS, FIRST_DL, CONV_RADIUS)
    pyr = build_pyramid(pts, lengths, NUM_LAYERS, FIRST_DL, CONV_RADIUS, limits)
    print(f"layer points {[len(p) for p in pyr.points]}, neighbour limits {limits}")
    calls = []  # (name, queries, supports, radius, limit)
    for layer in range(NUM_LAYERS):
        radius = CONV_RADIUS * FIRST_DL * 2**layer
        p = pyr.points[layer]
        calls.append((f"conv L{layer}", p, p, radius, limits[layer]))
        if layer < NUM_LAYERS - 1:
            q = pyr.points[layer + 1]
            calls.append((f"pool L{layer}", q, p, radius, limits[layer]))
            calls.append((f"up L{layer}", p, q, 2 * radius, 1))
    total_ours = total_tree = cpu_ours = cpu_tree = 0.0
    for name, q, s, radius, limit in calls:
        qd, sd = q.to(device), s.to(device)
        ql, sl = torch.tensor([len(q)], device=device), torch.tensor([len(s)], device=device)
        cpu = []
        t_ours, nb = best_of(lambda: radius_neighbors(qd, sd, ql, sl, radius, limit), args.repeats, cpu)
        qn, sn = q.numpy(), s.numpy()
        t_tree, idx = best_of(lambda: ckdtree_neighbors(qn, sn, radius, limit, args.threads), args.repeats, cpu)
        ours_np = nb.cpu().numpy()
        same = float((ours_np == idx).all(1).mean())
        same_set = float((np.sort(ours_np, 1) == np.sort(idx, 1)).all(1).mean())  # cKDTree orders ties its own way
        total_ours, total_tree = total_ours + t_ours, total_tree + t_tree
        cpu_ours, cpu_tree = cpu_ours + cpu[0], cpu_tree + cpu[1]
        print(f"radius_neighbors {name}: {len(q)} x {len(s)}, r={radius:.2f}, limit={limit}: ours "
              f"{t_ours * 1e3:.1f} ms (CPU {cpu[0] * 1e3:.0f}) | cKDTree(workers={args.threads}) "
              f"{t_tree * 1e3:.1f} ms (CPU {cpu[1] * 1e3:.0f}) | ratio {t_ours / t_tree:.2f} "
              f"(CPU {cpu[0] / max(cpu[1], 1e-9):.2f}) | rows identical {same:.4f}, same set {same_set:.4f}")
    print(f"radius_neighbors all {len(calls)} pyramid searches: ours {total_ours * 1e3:.1f} ms | cKDTree "
          f"{total_tree * 1e3:.1f} ms | ratio {total_ours / total_tree:.2f} (CPU time ratio "
          f"{cpu_ours / cpu_tree:.2f})")
    t_pyr, _ = best_of(lambda: build_pyramid(pts.to(device), lengths.to(device), NUM_LAYERS, FIRST_DL, CONV_RADIUS,
                                             limits), args.repeats)
    print(f"build_pyramid (5 layers, {len(pts)} points): {t_pyr * 1e3:.1f} ms")
    if args.skip_network:
        return

    layer_benchmark(pts, lengths, device, args.repeats)
    for precision in args.precision:
        network_benchmark(pts, pyr, device, precision, args.repeats)


def original_style_kpconv(q_pts, s_pts, neighbors, x, kpoints, weight, extent):
    """The original's formulation: the (M, H, K, 3) differences, dense influences, gather, two matmuls."""
    s_pad = torch.cat([s_pts, torch.full_like(s_pts[:1], 1e6)])
    x_pad = torch.cat([x, torch.zeros_like(x[:1])])
    rel = s_pad[neighbors] - q_pts[:, None, :]
    diff = rel[:, :, None, :] - kpoints[None, None]
    w = torch.clamp(1 - torch.sqrt(torch.sum(diff**2, dim=3)) / extent, min=0.0)  # (M, H, K)
    weighted = torch.matmul(w.transpose(1, 2), x_pad[neighbors])  # (M, K, C)
    return torch.sum(torch.matmul(weighted.permute(1, 0, 2), weight), dim=0)


def layer_benchmark(pts, lengths, device, repeats: int, width: int = 64, limit: int = 42) -> None:
    """One rigid KPConv 64 -> 64 on the layer-0 points (H = 42, the original KPConv's neighbour count at that layer),
    ours vs the original-style formulation, forward and forward+backward."""
    from sogm.model.kpconv import KPConv

    pts_d = pts.to(device)
    nb = radius_neighbors(pts_d, pts_d, lengths.to(device), lengths.to(device), CONV_RADIUS * FIRST_DL, limit)
    torch.manual_seed(0)
    conv = KPConv(width, width, CONV_RADIUS * FIRST_DL, 1.2 * FIRST_DL).to(device)
    x = torch.randn(len(pts), width, device=device, requires_grad=True)
    ours = lambda: conv(pts_d, pts_d, nb, x)  # noqa: E731
    peer = lambda: original_style_kpconv(pts_d, pts_d, nb, x, conv.kernel_points, conv.weight, conv.kp_extent)  # noqa: E731
    with torch.no_grad():
        torch.testing.assert_close(ours(), peer(), rtol=1e-3, atol=1e-3)  # same operator
    results = []
    for fn in (ours, peer):
        cpu = []
        t_f, _ = best_of(lambda: fn().detach(), repeats, cpu)
        t_fb, _ = best_of(lambda: fn().square().sum().backward(), repeats, cpu)
        results.append((t_f, t_fb, cpu))
    (of, ofb, oc), (pf, pfb, pc) = results
    print(f"KPConv {width}->{width}, {len(pts)} points, H={nb.shape[1]}, K=15: ours forward {of * 1e3:.0f} ms "
          f"(CPU {oc[0]:.2f} s), forward+backward {ofb * 1e3:.0f} ms (CPU {oc[1]:.2f} s) | original-style "
          f"{pf * 1e3:.0f} / {pfb * 1e3:.0f} ms (CPU {pc[0]:.2f} / {pc[1]:.2f} s) | speed-up {pf / of:.1f}x / "
          f"{pfb / ofb:.1f}x (CPU {pc[0] / oc[0]:.1f}x / {pc[1] / oc[1]:.1f}x)")


def network_benchmark(pts, pyr, device, precision: str, repeats: int) -> None:
    """Default KP-FCNN (3 one-hot frame features, 3 classes): forward and forward+backward, training mode.
    precision 'bf16' runs the network under torch.autocast (bfloat16 matmuls, float32 weights and loss)."""
    import contextlib

    autocast = (lambda: torch.autocast(device.type, dtype=torch.bfloat16)) if precision == "bf16" \
        else contextlib.nullcontext
    torch.manual_seed(0)
    net = KPFCNN(3, 3).to(device)
    pyr_d = pyr.to(device)
    feats = torch.nn.functional.one_hot(torch.arange(len(pts), device=device) % 3, 3).float()
    labels = torch.randint(0, 3, (len(pts),), device=device)
    params = sum(p.numel() for p in net.parameters())

    def forward():
        with torch.no_grad(), autocast():
            return net(feats, pyr_d)[1]

    def forward_backward():
        net.zero_grad(set_to_none=True)
        with autocast():
            logits = net(feats, pyr_d)[1]
        loss = torch.nn.functional.cross_entropy(logits.float(), labels)
        loss.backward()
        return loss

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    rss0 = peak_rss_mb()  # the process's peak so far (scan, pyramid, neighbour benchmarks)
    cpu = []
    t_f, _ = best_of(forward, repeats, cpu)
    t_fb, _ = best_of(forward_backward, repeats, cpu)
    mem = (f"peak CUDA memory {torch.cuda.max_memory_allocated() / 2**20:.0f} MiB" if device.type == "cuda"
           else f"peak RSS {peak_rss_mb():.0f} MiB (+{peak_rss_mb() - rss0:.0f} MiB in the network runs)")
    print(f"KPFCNN default {precision} ({params / 1e6:.1f} M parameters), {len(pts)} layer-0 points: forward "
          f"{t_f * 1e3:.0f} ms = {len(pts) / t_f / 1e3:.1f} k points/s (process CPU {cpu[0]:.2f} s) | forward+backward "
          f"{t_fb * 1e3:.0f} ms = {len(pts) / t_fb / 1e3:.1f} k points/s (process CPU {cpu[1]:.2f} s) | {mem}")
    if precision == "fp32":
        gemm_bound(net, forward_backward, len(pts), device, repeats)


def gemm_bound(net, step, n_points: int, device, repeats: int) -> None:
    """How fast one step could be if it were nothing but its dense matrix products, at this machine's GEMM rate.

    The dense products (the KPConv weights, per kernel point, unary layers, head) are counted by torch's
    FlopCounterMode in a step whose sparse aggregations are stood in for by zeros of the same shape (the
    counter would read a sparse CSR product as a dense one). The rate: the best of an (N, 960) x (960, 128)
    fp32 GEMM, N the layer-0 points, at the benchmark's thread count."""
    from torch.utils.flop_counter import FlopCounterMode

    from sogm.model.kpconv import ops

    class NoAggregation:
        @staticmethod
        def apply(crow, col, val, num_rows, x):
            return x.new_zeros((num_rows, x.shape[1])) + 0.0 * x[:1]

    real = ops._SparseAggregate
    try:
        ops._SparseAggregate = NoAggregation
        with FlopCounterMode(display=False) as counter:
            step()
    finally:
        ops._SparseAggregate = real
    counts = {str(k): v for k, v in counter.get_flop_counts()["Global"].items()}
    flops = counts.get("aten.mm", 0) + counts.get("aten.addmm", 0) + counts.get("aten.bmm", 0)
    a = torch.randn(n_points, 960, device=device)
    b = torch.randn(960, 128, device=device)
    t, _ = best_of(lambda: a @ b, repeats)
    rate = 2 * a.shape[0] * a.shape[1] * b.shape[1] / t
    print(f"dense matrix products: {flops / 1e9:.0f} GFLOP per forward+backward; this machine's GEMM "
          f"{rate / 1e9:.0f} GFLOP/s, so at most {n_points / (flops / rate) / 1e3:.1f} k points/s from them alone")


if __name__ == "__main__":
    main()
