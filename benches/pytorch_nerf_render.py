"""PyTorch timing of the NeRF render that benches/nerf.rs measures, on the same machine, for the ratio in the
notes: 512 rays x 64 samples projected into 20 source views (colours 160x120, 32 mapped feature channels at
40x30), grid_sample (align_corners=True) of both, masked mean / variance over the valid views, the paper-width
VanillaNeRF (width 256, depth 4, colour width 128, 10 / 4 frequencies), raw2outputs, the masked colour and depth
losses, and backward into the feature maps and every MLP parameter. Not run by CI.

    pip install torch
    python3 benches/pytorch_nerf_render.py [--threads 2]
"""
import argparse
import math
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

R, S, V = 512, 64, 20
H, W, HF, WF, M = 120, 160, 30, 40, 32
WIDTH, DEPTH, WC, PF, DF = 256, 4, 128, 10, 4


def pe(x, n):
    s = [torch.sin(x * 2.0**k) for k in range(n)]
    c = [torch.sin(x * 2.0**k + math.pi / 2) for k in range(n)]
    return torch.cat([x] + s + c, dim=-1)


class VanillaNeRF(nn.Module):
    def __init__(self, feat):
        super().__init__()
        nin = 3 + 6 * PF + feat
        self.base = nn.ModuleList([nn.Linear(nin if i == 0 else WIDTH, WIDTH) for i in range(DEPTH)])
        self.sigma = nn.Linear(WIDTH + nin, 1)
        self.bottleneck = nn.Linear(WIDTH + nin, WIDTH)
        self.rgb_hidden = nn.Linear(WIDTH + 3 + 6 * DF, WC)
        self.rgb_out = nn.Linear(WC, 3)

    def forward(self, x, d, feat):
        inp = torch.cat([pe(x, PF), feat], -1)
        h = inp
        for lin in self.base:
            h = F.relu(lin(h))
        h = torch.cat([h, inp], -1)
        sigma = F.relu(self.sigma(h))
        b = torch.cat([self.bottleneck(h), pe(d, DF)], -1)
        rgb = torch.sigmoid(self.rgb_out(F.relu(self.rgb_hidden(b))))
        return rgb, sigma


def cameras(g):
    """20 pinhole cameras on a circle of radius 3 around the origin, looking at it (world-to-pixel 3x4)."""
    k = torch.tensor([[150.0, 0, W / 2], [0, 150.0, H / 2], [0, 0, 1]], dtype=torch.float64)
    mats = []
    for i in range(V):
        a = 2 * math.pi * i / V
        c = torch.tensor([3 * math.cos(a), 3 * math.sin(a), 1.2 + 0.3 * torch.rand(1, generator=g).item()], dtype=torch.float64)
        f = -c / c.norm()
        r = torch.linalg.cross(f, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
        r = r / r.norm()
        u = torch.linalg.cross(r, f)
        rot = torch.stack([r, -u, f])  # camera x right, y down, z forward
        mats.append(k @ torch.cat([rot, (-rot @ c)[:, None]], 1))
    return torch.stack(mats).float()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    g = torch.Generator().manual_seed(0)
    mats = cameras(g)
    colors = torch.rand(V, 3, H, W, generator=g)
    feats = torch.randn(V, M, HF, WF, generator=g).requires_grad_(True)
    mlp = VanillaNeRF(2 * (3 + M))
    o = torch.tensor([3.0, 0.0, 1.5])
    dirs = F.normalize(torch.tensor([-1.0, 0.0, -0.3]) + 0.3 * torch.randn(R, 3, generator=g), dim=-1)
    z = torch.linspace(0.2, 8.0, S).expand(R, S)
    gt_rgb, gt_d = torch.rand(R, 3, generator=g), 1 + 3 * torch.rand(R, generator=g)

    def step():
        pts = (o + z[..., None] * dirs[:, None]).reshape(-1, 3)  # (P, 3)
        ph = torch.cat([pts, torch.ones(len(pts), 1)], 1)
        q = torch.einsum("vij,pj->vpi", mats, ph)  # (V, P, 3)
        px = q[..., :2] / q[..., 2:].clamp_min(1e-8)
        valid = (q[..., 2] > 0) & (px[..., 0] >= 0) & (px[..., 1] >= 0) & (px[..., 0] <= W - 1) & (px[..., 1] <= H - 1)
        grid = torch.stack([px[..., 0] / (W - 1), px[..., 1] / (H - 1)], -1) * 2 - 1  # align_corners=True
        s_rgb = F.grid_sample(colors, grid[:, :, None], align_corners=True)[..., 0]  # (V, 3, P)
        s_feat = F.grid_sample(feats, grid[:, :, None], align_corners=True)[..., 0]  # (V, M, P)
        f = torch.cat([s_rgb, s_feat], 1).permute(2, 0, 1)  # (P, V, 3 + M)
        m = valid.T[..., None].float()  # (P, V, 1)
        n = m.sum(1) + 1e-8
        mean = (f * m).sum(1) / n
        var = (((f - mean[:, None]) ** 2) * m).sum(1) / n
        has = (m.sum(1) > 0).float()
        feat = torch.cat([mean, torch.exp(-var) * has], -1)
        rgb, sigma = mlp(pts, dirs[:, None].expand(R, S, 3).reshape(-1, 3), feat)
        rgb, sigma = rgb.reshape(R, S, 3), sigma.reshape(R, S)
        alpha = 1 - torch.exp(-sigma)
        trans = torch.cumprod(torch.cat([torch.ones(R, 1), 1 - alpha + 1e-10], 1), 1)[:, :-1]
        w = alpha * trans
        col = (w[..., None] * rgb).sum(1)
        depth = ((w * z).sum(1) / (w.sum(1) + 1e-8)).clamp(0.2, 8.0)
        mask = (valid.T.reshape(R, S, V).sum(-1) >= 2).sum(1) > S // 16
        mk = mask.float()
        loss = (((col - gt_rgb) ** 2).sum(1) * mk).sum() / (mk.sum() + 1e-6)
        loss = loss + ((depth - gt_d).abs() * mk).sum() / (mk.sum() + 1e-6)
        loss.backward()
        mlp.zero_grad()
        feats.grad = None

    step()
    ts = []
    for _ in range(7):
        t = time.perf_counter()
        step()
        ts.append(time.perf_counter() - t)
    ts.sort()
    print(f"pytorch nerf render {R}x{S} over {V} views fwd+bwd: best {ts[0]:.3f} s, median {ts[3]:.3f} s ({a.threads} threads)")


if __name__ == "__main__":
    main()
