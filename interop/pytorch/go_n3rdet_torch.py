"""GO-N3RDet in PyTorch: a second, independent implementation of one training pass.

Written from the paper (GO-N3RDet, CVPR 2025) and the repository's docs/ (docs/reference.md,
docs/decisions.md, docs/architecture.md "The detector, stage by stage" and "The NeRF branch, stage by stage",
docs/trace-format.md), with PyTorch's own ops wherever one exists (conv2d/conv3d, conv_transpose3d,
batch_norm, max_pool2d, interpolate, grid_sample, searchsorted, cumprod, torchvision's sigmoid_focal_loss).

It reads a trace written by `go-n3rdet trace` (the config, the parameters and every input, the random draws
included), builds the model the config describes, runs forward and backward, and returns its own trace with the
same names: `act.*`, `loss.*` and `grad.*` (and the trace's `input.*` and `param.*` unchanged).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import save_file
from torchvision.ops import sigmoid_focal_loss

FORMAT = "go-n3rdet-trace-2"
FEATURE_STRIDE = 4.0
# names the forward pass's stages for torch.profiler (bench_step.py --profile); free when no profiler runs
stage = torch.profiler.record_function
PEOM_PE_FREQS = 10
F32_EPS = float(np.finfo(np.float32).eps)


# --------------------------------------------------------------------------------------------------------------
# reading and writing traces (docs/trace-format.md)


@dataclass
class Trace:
    """A trace file: tensors by name, the metadata and the names in data-flow order."""

    tensors: dict
    meta: dict
    order: list

    @property
    def config(self) -> dict:
        return tomllib.loads(self.meta["config"])

    def get(self, name: str):
        return self.tensors.get(name)


def read_trace(path: str) -> Trace:
    """Reads a safetensors trace and checks its format."""
    tensors = {}
    with safe_open(path, framework="pt") as f:
        meta = f.metadata() or {}
        for k in f.keys():
            tensors[k] = f.get_tensor(k)
    fmt = meta.get("format")
    if fmt != FORMAT:
        raise SystemExit(f"{path}: format {fmt!r}, this port reads {FORMAT!r} (docs/trace-format.md)")
    order = [n for n in meta.get("order", "").split("\n") if n]
    return Trace(tensors, meta, order)


def write_trace(path: str, base: Trace, acts: list, losses: list, grads: list) -> None:
    """Writes the port's trace: the base trace's inputs and parameters, then our activations, losses and
    gradients, in data-flow order, with the base's metadata (the producer named)."""
    out, order = {}, []
    for n in base.order:
        if n.startswith("input.") or n.startswith("param."):
            out[n] = base.tensors[n].clone().contiguous()
            order.append(n)
    for n, t in acts + losses + grads:
        out[n] = t.detach().clone().contiguous()
        order.append(n)
    meta = dict(base.meta)
    meta["order"] = "\n".join(order)
    meta["producer"] = f"interop/pytorch (torch {torch.__version__})"
    tmp = path + ".partial"
    save_file(out, tmp, metadata=meta)
    import os

    os.replace(tmp, path)


# --------------------------------------------------------------------------------------------------------------
# small pieces


def encode(x: torch.Tensor, n_freq: int) -> torch.Tensor:
    """Sinusoidal position encoding (docs/reference.md, "NeRF MLP"): [x, sin(2^k x_j), cos(2^k x_j)] with k-major
    blocks, no π factor: (N, 3) -> (N, 3 + 6 n_freq). cos(t) is sin(t + π/2) without the rounding of the sum."""
    if n_freq == 0:
        return x
    scaled = torch.cat([x * (2.0**k) for k in range(n_freq)], dim=-1)
    return torch.cat([x, torch.sin(scaled), torch.cos(scaled)], dim=-1)


def sample_maps(maps: torch.Tensor, px: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of maps (V, C, H, W) at pixel coordinates px (V, P, 2) = (x along W, y along H), zero
    outside (docs/architecture.md, "Numerical conventions"): (V, P, C). grid_sample with
    align_corners=True maps g to (g + 1)/2·(size − 1), so pixel x is g = 2x/(W − 1) − 1."""
    _, _, h, w = maps.shape
    scale = px.new_tensor([2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)])
    grid = (px * scale - 1.0).unsqueeze(1)  # (V, 1, P, 2)
    out = F.grid_sample(maps, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out[:, :, 0, :].permute(0, 2, 1)


def masked_mean_var(samples: torch.Tensor, valid: torch.Tensor):
    """Mean and variance over the valid views (docs/decisions.md, "NeRF branch"): samples (V, P, C), valid
    (V, P) -> mean, var (P, C), count (P); Σ / (n + 1e-8), zero where no view is valid."""
    m = valid.to(samples.dtype).unsqueeze(-1)
    n = valid.sum(0)
    denom = (n.to(samples.dtype) + 1e-8).unsqueeze(-1)
    mean = (samples * m).sum(0) / denom
    var = (((samples - mean.unsqueeze(0)) ** 2) * m).sum(0) / denom
    return mean, var, n


def project(P: torch.Tensor, pts: torch.Tensor):
    """Projects world points pts (P, 3) with 4x4 matrices P (V, 4, 4): (x, y) / z (V, P, 2) and z (V, P)."""
    hom = torch.cat([pts, torch.ones_like(pts[:, :1])], 1)
    q = torch.einsum("vij,pj->vpi", P[:, :3, :], hom)
    return q[..., :2] / q[..., 2:3], q[..., 2]


def grid_points(origin, n, v, dtype) -> torch.Tensor:
    """Min corners origin − n/2·v + i·v, ix slowest and iz fastest (docs/reference.md, "Head: location points")."""
    axes = [torch.arange(n[a], dtype=dtype) * v[a] + (origin[a] - n[a] / 2.0 * v[a]) for a in range(3)]
    gx, gy, gz = torch.meshgrid(*axes, indexing="ij")
    return torch.stack([gx, gy, gz], -1).reshape(-1, 3)


def volume_out(fused, n_vox, count, positions, offsets, pixels, color_pixels, valid) -> dict:
    """What a fusion hands on: the volume (C, X, Y, Z) from the fused (N, C), the valid-view count per voxel, the
    positions the NeRF branch queries, PEOM's offsets (or None), the feature and colour pixels each view
    contributes from (V, N, 2) and which views are valid (V, N)."""
    return dict(
        features=fused.T.reshape(fused.shape[1], *n_vox),
        count=count,
        positions=positions,
        offsets=offsets,
        pixels=pixels,
        color_pixels=color_pixels,
        valid=valid,
    )


def linear(p: dict, name: str, x: torch.Tensor) -> torch.Tensor:
    return F.linear(x, p[f"{name}.weight"], p.get(f"{name}.bias"))


# --------------------------------------------------------------------------------------------------------------
# the model


class Port:
    """One training pass of the detector the trace's config describes.

    docs/architecture.md, "The detector, stage by stage"."""

    def __init__(self, trace: Trace, dtype=torch.float64):
        self.t = trace
        self.cfg = trace.config
        self.dtype = dtype
        self.p = {}
        bb = self.cfg["backbone"]
        for n in trace.order:
            if not n.startswith("param."):
                continue
            name = n[len("param.") :]
            x = trace.tensors[n]
            if x.is_floating_point():
                x = x.to(dtype).clone()
                x.requires_grad_(self.trainable(name, bb))
            self.p[name] = x
        self.tv = self.torchvision_resnet() if bb.get("width", 1.0) == 1.0 else None

    def torchvision_resnet(self):
        """torchvision's own ResNet for a full-width backbone, holding the trace's backbone tensors (which it then
        owns: `self.p["backbone.*"]` become its parameters and buffers, so gradients are collected from it)."""
        import torchvision

        depth = self.cfg["backbone"]["depth"]
        net = getattr(torchvision.models, f"resnet{depth}")().to(self.dtype)
        sd = {n[len("backbone.") :]: t.detach() for n, t in self.p.items() if n.startswith("backbone.")}
        missing, unexpected = net.load_state_dict(sd, strict=False)
        assert not unexpected and all(m.startswith("fc.") for m in missing), (missing, unexpected)
        bb = self.cfg["backbone"]
        for n, t in list(net.named_parameters()) + list(net.named_buffers()):
            if n.startswith("fc."):
                continue
            if t.is_floating_point():
                t.requires_grad_(self.trainable(f"backbone.{n}", bb))
            self.p[f"backbone.{n}"] = t
        return net

    # which parameters train (docs/reference.md, "Backbone"; docs/architecture.md, "The detector, stage by stage")
    @staticmethod
    def trainable(name: str, bb: dict) -> bool:
        if name.endswith(("running_mean", "running_var", "num_batches_tracked")):
            return False
        if not name.startswith("backbone."):
            return True
        stage = Port.backbone_stage(name)
        if stage <= bb["frozen_stages"]:
            return False
        is_bn = ".bn" in name or ".downsample.1." in name
        return not (is_bn and bb.get("norm_eval", True))

    @staticmethod
    def backbone_stage(name: str) -> int:
        part = name.split(".")[1]
        return int(part[len("layer") :]) if part.startswith("layer") else 0

    def bn(self, name: str, x: torch.Tensor, batch_stats: bool) -> torch.Tensor:
        p = self.p
        return F.batch_norm(
            x,
            p[f"{name}.running_mean"].clone(),
            p[f"{name}.running_var"].clone(),
            p[f"{name}.weight"],
            p[f"{name}.bias"],
            training=batch_stats,
            momentum=0.1,
            eps=1e-5,
        )

    # ---- ResNet (torchvision layout, widths scaled by backbone.width) ----------------------------------------

    def backbone(self, x: torch.Tensor):
        bb = self.cfg["backbone"]
        depth = bb["depth"]
        blocks = {18: [2, 2, 2, 2], 34: [3, 4, 6, 3], 50: [3, 4, 6, 3]}.get(depth, [3, 4, 23, 3])
        bottleneck = depth >= 50
        norm_eval = bb.get("norm_eval", True)

        def batch_stats(stage: int) -> bool:
            return not norm_eval and stage > bb["frozen_stages"]

        if self.tv is not None:
            return self.backbone_torchvision(x, batch_stats)
        p = self.p
        h = F.conv2d(x, p["backbone.conv1.weight"], stride=2, padding=3)
        h = F.relu(self.bn("backbone.bn1", h, batch_stats(0)))
        h = F.max_pool2d(h, 3, 2, 1)
        outs = []
        for li, nb in enumerate(blocks):
            for bi in range(nb):
                pre = f"backbone.layer{li + 1}.{bi}"
                stride = 2 if bi == 0 and li > 0 else 1
                bs = batch_stats(li + 1)
                n_convs = 3 if bottleneck else 2
                y = h
                for ci in range(n_convs):
                    w = p[f"{pre}.conv{ci + 1}.weight"]
                    k = w.shape[-1]
                    s = stride if (ci == 1 if bottleneck else ci == 0) else 1
                    y = self.bn(f"{pre}.bn{ci + 1}", F.conv2d(y, w, stride=s, padding=k // 2), bs)
                    if ci < n_convs - 1:
                        y = F.relu(y)
                if f"{pre}.downsample.0.weight" in p:
                    idt = F.conv2d(h, p[f"{pre}.downsample.0.weight"], stride=stride)
                    idt = self.bn(f"{pre}.downsample.1", idt, bs)
                else:
                    idt = h
                h = F.relu(y + idt)
            outs.append(h)
        return outs

    def backbone_torchvision(self, x, batch_stats):
        """C2..C5 of torchvision's ResNet, each BN in training mode (batch statistics) or eval mode by its stage."""
        net = self.tv
        stages = [(0, [net.bn1])] + [
            (i + 1, [m for m in l.modules() if isinstance(m, torch.nn.BatchNorm2d)])
            for i, l in enumerate([net.layer1, net.layer2, net.layer3, net.layer4])
        ]
        for stage_i, bns in stages:
            for m in bns:
                m.train(batch_stats(stage_i))
        h = net.maxpool(net.relu(net.bn1(net.conv1(x))))
        outs = []
        for layer in (net.layer1, net.layer2, net.layer3, net.layer4):
            h = layer(h)
            outs.append(h)
        return outs

    # ---- FPN: P2 only (docs/reference.md, "FPN") -------------------------------------------------------------

    def fpn_p2(self, cs, hw):
        p = self.p
        lat = [
            F.conv2d(c, p[f"neck.lateral_convs.{i}.conv.weight"], p[f"neck.lateral_convs.{i}.conv.bias"])
            for i, c in enumerate(cs)
        ]
        for i in range(3, 0, -1):
            lat[i - 1] = lat[i - 1] + F.interpolate(lat[i], size=lat[i - 1].shape[-2:], mode="nearest")
        p2 = F.conv2d(lat[0], p["neck.fpn_convs.0.conv.weight"], p["neck.fpn_convs.0.conv.bias"], padding=1)
        return p2[:, :, : hw[0] // 4, : hw[1] // 4]

    # ---- the voxel volume: mean fusion or PEOM
    # (paper Eqs. 4-9; docs/decisions.md, "PEOM in the released code", "PEOM position frame")

    def volume(self, p2, P_img, origin):
        vc = self.cfg["volume"]
        n_vox, vs = vc["n_voxels"], vc["voxel_size"]
        pts = grid_points(origin.tolist(), n_vox, vs, self.dtype)
        hf, wf = p2.shape[-2:]
        P_feat = P_img.clone()
        P_feat[:, :2, :] /= FEATURE_STRIDE
        uv, z = project(P_feat, pts)
        uv = uv.clamp(-1e6, 1e6)
        if vc["fusion"] == "mean":
            r = torch.round(uv)  # round half to even
            valid = (z > 0) & (r[..., 0] >= 0) & (r[..., 1] >= 0) & (r[..., 0] < wf) & (r[..., 1] < hf)
            f = sample_maps(p2, r)  # exact at integer pixels
            mean, _, count = masked_mean_var(f, valid)
            return volume_out(mean, n_vox, count, pts, None, r, torch.round(uv * FEATURE_STRIDE), valid)
        return self.peom(p2, P_img, uv, z, pts, origin)

    def peom(self, p2, P_img, uv, z, pts, origin):
        vc = self.cfg["volume"]
        n_vox, vs = vc["n_voxels"], vc["voxel_size"]
        V, C, hf, wf = p2.shape
        n = pts.shape[0]
        enc_mode = vc.get("peom_encoding", "world")
        if enc_mode == "world":
            offset_pos = pts
        else:
            half = pts.new_tensor([n_vox[a] * vs[a] / 2.0 for a in range(3)])
            offset_pos = (pts - origin) / half
        # Eq. 4: Δ = m·tanh(MLP([F(u'), PE(p)]))
        if vc.get("peom_offsets", True):
            fu = sample_maps(p2, uv)  # (V, N, C)
            pe = encode(offset_pos, PEOM_PE_FREQS).unsqueeze(0).expand(V, -1, -1)
            hid = F.relu(linear(self.p, "volume.peom.offset_mlp.0", torch.cat([fu, pe], -1)))
            off = torch.tanh(linear(self.p, "volume.peom.offset_mlp.2", hid)) * vc["max_offset"]
        else:
            off = torch.zeros_like(uv)
        adj = uv + off
        valid = (z > 0) & (adj[..., 0] >= 0) & (adj[..., 1] >= 0) & (adj[..., 0] <= wf - 1) & (adj[..., 1] <= hf - 1)
        # Eqs. 5-6: bilinear features at the adjusted pixels
        f = sample_maps(p2, adj)  # (V, N, C)
        count = valid.sum(0)
        has = count > 0
        # Eq. 7: channel-wise max (or mean) over the valid views
        if vc.get("peom_pool", "max") == "max":
            masked = torch.where(valid.unsqueeze(-1), f, torch.full_like(f, -math.inf))
            pooled = torch.where(has.unsqueeze(-1), masked.max(0).values, torch.zeros_like(f[0]))
        else:
            pooled, _, _ = masked_mean_var(f, valid)
        # Eq. 8: the valid view with the largest feature norm, its adjusted pixel lifted back at its depth
        norms = torch.where(valid, (f.detach() ** 2).sum(-1), torch.full_like(z, -math.inf))
        best = norms.argmax(0)  # first maximum: ties go to the lowest index
        j = torch.arange(n)
        sel = adj[best, j]  # (N, 2) feature pixels
        zb = z[best, j]
        M = P_img[best, :3, :3]
        p4 = P_img[best, :3, 3]
        pix = torch.cat([sel * FEATURE_STRIDE, torch.ones_like(sel[:, :1])], 1) * zb.unsqueeze(1)
        lifted = torch.linalg.solve(M, (pix - p4).unsqueeze(-1)).squeeze(-1)
        ps = torch.where(has.unsqueeze(1), lifted, pts)
        # Eq. 9: V_encoded = V_pooled + Enc(PE(p_s))
        vol = pooled
        if enc_mode != "off":
            if enc_mode == "world":
                pe_s = encode(ps, PEOM_PE_FREQS)
            else:
                pe_s = encode((ps - pts) / ps.new_tensor(vs), PEOM_PE_FREQS)
            e = linear(self.p, "volume.peom.pos_encoder.2", F.relu(linear(self.p, "volume.peom.pos_encoder.0", pe_s)))
            vol = vol + e
        vol = vol * has.to(vol.dtype).unsqueeze(1)
        return volume_out(vol, n_vox, count, ps, off, adj, adj * FEATURE_STRIDE, valid)

    # ---- the NeRF branch (paper §3.3; docs/reference.md "Voxel opacity", "NeRF MLP", "NeRF rendering") ---------

    def nerf_base(self, pe, g):
        nc = self.cfg["nerf"]
        inp = torch.cat([pe, g], -1)
        h = inp
        for i in range(nc["net_depth"]):
            h = F.relu(linear(self.p, f"nerf_mlp.mlp.base.hidden_layers.{i}", h))
        return torch.cat([h, inp], -1)

    def density_for_opacity(self, pe, g):
        raw = linear(self.p, "nerf_mlp.mlp.sigma_layer.output_layer", self.nerf_base(pe, g))
        act = self.cfg["nerf"].get("opacity_activation", "relu")
        return F.softplus(raw) if act == "softplus" else F.relu(raw)

    def nerf_forward(self, x, dirs, g):
        nc = self.cfg["nerf"]
        b = self.nerf_base(encode(x, nc["pos_freqs"]), g)
        sigma = F.relu(linear(self.p, "nerf_mlp.mlp.sigma_layer.output_layer", b))
        bott = linear(self.p, "nerf_mlp.mlp.bottleneck_layer.output_layer", b)
        h = torch.cat([bott, encode(dirs, nc["dir_freqs"])], -1)
        h = F.relu(linear(self.p, "nerf_mlp.mlp.rgb_layer.hidden_layers.0", h))
        rgb = torch.sigmoid(linear(self.p, "nerf_mlp.mlp.rgb_layer.output_layer", h))
        return rgb, sigma

    def aggregate(self, rgb_maps, feat_maps, rgb_px, feat_px, valid):
        """g = [mean rgb, mean feat, exp(−var rgb), exp(−var feat)] over the valid views."""
        mr, vr, count = masked_mean_var(sample_maps(rgb_maps, rgb_px), valid)
        mf, vf, _ = masked_mean_var(sample_maps(feat_maps, feat_px), valid)
        has = (count > 0).to(mr.dtype).unsqueeze(1)
        return torch.cat([mr, mf, torch.exp(-vr) * has, torch.exp(-vf) * has], 1), count

    def voxel_opacity(self, maps, vol, cams):
        nc = self.cfg["nerf"]
        rgb_maps, feat_maps = maps
        g, count = self.aggregate(rgb_maps, feat_maps, vol["color_pixels"], vol["pixels"], vol["valid"])
        has = (count > 0).to(g.dtype).unsqueeze(1)
        pe = encode(vol["positions"], nc["pos_freqs"])
        if not nc.get("oom", False):
            sigma = self.density_for_opacity(pe, g)
            return (1.0 - torch.exp(-sigma)) * has, None
        # OOM (Eqs. 19-22; docs/decisions.md, "OOM"): the K nearest valid views per voxel
        centers = cams["centers"]  # (V, 3)
        pos = vol["positions"]
        V, n = vol["valid"].shape
        with torch.no_grad():
            d = torch.linalg.vector_norm(centers.unsqueeze(1) - pos.unsqueeze(0), dim=-1)  # (V, N)
            d = torch.where(vol["valid"], d, torch.full_like(d, math.inf))
            order = torch.sort(d, dim=0, stable=True).indices  # ties by view index
            k = min(nc["oom_views"], V)
            pairs = []
            for r in range(k):
                views = order[r]
                ok = torch.isfinite(d[views, torch.arange(n)])
                pairs.append(torch.stack([views, torch.arange(n), ok.to(torch.long)], 1))
            pairs = torch.stack(pairs, 1).reshape(-1, 3)  # voxel-major, nearest first
            pairs = pairs[pairs[:, 2] == 1]
        pv, pj = pairs[:, 0], pairs[:, 1]
        xr = sample_maps(rgb_maps, vol["color_pixels"])[pv, pj]
        xf = sample_maps(feat_maps, vol["pixels"])[pv, pj]
        x = torch.cat([xr, xf], 1)
        xw = x.shape[1]
        gij = torch.cat([x, g[pj, xw : 2 * xw]], 1)
        a = 1.0 - torch.exp(-self.density_for_opacity(pe[pj], gij))  # (P, 1)
        dist = torch.linalg.vector_norm(pos[pj] - centers[pv], dim=1, keepdim=True)
        kcount = torch.zeros(n, dtype=g.dtype).index_add_(0, pj, torch.ones_like(pj, dtype=g.dtype))
        mean = torch.zeros(n, 1, dtype=g.dtype).index_add(0, pj, a) / kcount.clamp(min=1).unsqueeze(1)
        dev = a - mean[pj]
        m = max(int((kcount > 0).sum()), 1)
        consistency = (dev * dev).sum() / m
        w = 1.0 / (dist + 1e-5)
        wsum = torch.zeros(n, 1, dtype=g.dtype).index_add(0, pj, w)
        wa = torch.zeros(n, 1, dtype=g.dtype).index_add(0, pj, a * w)
        weighted = wa / (wsum + (kcount == 0).to(g.dtype).unsqueeze(1))
        return weighted * has, consistency

    def shade(self, maps, P_img, hw, rays_o, rays_d, z):
        """Colour and density at samples z (R, S) of the rays, and which samples ≥ 2 views see."""
        rgb_maps, feat_maps = maps
        R, S = z.shape
        pts = (rays_o.unsqueeze(1) + z.unsqueeze(-1) * rays_d.unsqueeze(1)).reshape(-1, 3)
        hom = torch.cat([pts, torch.ones_like(pts[:, :1])], 1)
        q = torch.einsum("vij,pj->vpi", P_img[:, :3, :], hom)
        px = (q[..., :2] / q[..., 2:3].clamp(min=1e-8)).clamp(-1e6, 1e6)
        h, w = hw
        valid = (q[..., 2] > 0) & (px[..., 0] >= 0) & (px[..., 1] >= 0) & (px[..., 0] <= w - 1) & (px[..., 1] <= h - 1)
        hf, wf = feat_maps.shape[-2:]
        fscale = px.new_tensor([(max(wf, 2) - 1) / (max(w, 2) - 1), (max(hf, 2) - 1) / (max(h, 2) - 1)])
        g, count = self.aggregate(rgb_maps, feat_maps, px, px * fscale, valid)
        dirs = rays_d.unsqueeze(1).expand(R, S, 3).reshape(-1, 3)
        rgb, sigma = self.nerf_forward(pts, dirs, g)
        return rgb.reshape(R, S, 3), sigma.reshape(R, S), (count >= 2).reshape(R, S)

    def sample_depths(self, maps, P_img, hw, rays_o, rays_d, seen):
        """The depths the rays are rendered at: the stratified draws, or DIS (docs/decisions.md, "DIS")."""
        nc = self.cfg["nerf"]
        z_u = self.t.get("input.nerf.uniform_depths").to(self.dtype)
        if nc["sampler"] == "uniform":
            return z_u
        with torch.no_grad():
            _, rho_m, _ = self.shade(maps, P_img, hw, rays_o, rays_d, z_u)
            R, nu = z_u.shape
            q = (rays_o.unsqueeze(1) + z_u.unsqueeze(-1) * rays_d.unsqueeze(1)).reshape(-1, 3)
            k = min(nc["dis_knn"], seen.shape[0])
            dd = ((q.unsqueeze(1) - seen.unsqueeze(0)) ** 2).sum(-1).sqrt()
            knn = torch.topk(dd, k, dim=1, largest=False).values.mean(1)
            rho_v = (1.0 / (knn + 1e-6)).reshape(R, nu)
            w = nc["dis_alpha"] * rho_m / (rho_m.sum(1, keepdim=True) + 1e-5) + nc["dis_beta"] * rho_v / (
                rho_v.sum(1, keepdim=True) + 1e-5
            )
            pdf = w / (w.sum(1, keepdim=True) + 1e-5)
            cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, 1)], 1)  # (R, nu + 1)
            u = self.t.get("input.nerf.dis_u").to(self.dtype).contiguous()
            idx = torch.searchsorted(cdf.contiguous(), u, right=True)
            below = (idx - 1).clamp(min=0)
            above = idx.clamp(max=nu)
            bins = torch.cat([z_u, z_u[:, -1:]], 1)
            cb, ca = cdf.gather(1, below), cdf.gather(1, above)
            bb, ba = bins.gather(1, below), bins.gather(1, above)
            denom = ca - cb
            denom = torch.where(denom < 1e-5, torch.ones_like(denom), denom)
            zi = torch.sort(bb + (u - cb) / denom * (ba - bb), 1).values
            if nc.get("render_from", "union") == "importance":
                return zi
            return torch.sort(torch.cat([z_u, zi], 1), 1).values

    def render(self, maps, P_img, hw, seen):
        nc = self.cfg["nerf"]
        ti = self.t.get
        rays_o = ti("input.nerf.ray_origin").to(self.dtype)
        rays_d = ti("input.nerf.ray_dir").to(self.dtype)
        gt_rgb = ti("input.nerf.ray_rgb").to(self.dtype)
        gt_d = ti("input.nerf.ray_depth").to(self.dtype)
        z = self.sample_depths(maps, P_img, hw, rays_o, rays_d, seen)
        rgb, sigma, seen2 = self.shade(maps, P_img, hw, rays_o, rays_d, z)
        # volume rendering: α = 1 − e^−σ, T_j = Π_{i<j}(1 − α_i + 1e−10), w = α T
        alpha = 1.0 - torch.exp(-sigma)
        trans = torch.cumprod(1.0 - alpha + 1e-10, 1)
        trans = torch.cat([torch.ones_like(trans[:, :1]), trans[:, :-1]], 1)
        wts = alpha * trans
        col = (wts.unsqueeze(-1) * rgb).sum(1)
        wsum = wts.sum(1)
        floor = nc.get("depth_weight_floor", 0.0)
        if floor > 0:
            wsum = wsum.clamp(min=floor)
        depth = ((wts * z).sum(1) / (wsum + 1e-8)).clamp(float(z.min()), float(z.max()))
        S = z.shape[1]
        mask = (seen2.sum(1) > S // 16).to(self.dtype)
        nvs = (((col - gt_rgb) ** 2).sum(1) * mask).sum() / (mask.sum() + 1e-6)
        md = mask * (gt_d > 0).to(self.dtype)
        dl = ((depth - gt_d).abs() * md).sum() / (md.sum() + 1e-6)
        return col, depth, z, nvs, dl

    # ---- 3D neck (docs/reference.md, "3D neck") ---------------------------------------------------------------

    def conv_bn(self, x, conv_w, bn, relu, stride=1, padding=1):
        y = self.bn(bn, F.conv3d(x, conv_w, stride=stride, padding=padding), True)
        return F.relu(y) if relu else y

    def neck3d(self, x):
        p = self.p
        downs, h = [], x
        for i in range(3):
            pre = f"neck_3d.down_layer_{i}.0"
            s = 1 if i == 0 else 2
            y = self.conv_bn(h, p[f"{pre}.conv0.conv.weight"], f"{pre}.conv0.bn", True, stride=s)
            y = self.conv_bn(y, p[f"{pre}.conv1.conv.weight"], f"{pre}.conv1.bn", False)
            if f"{pre}.downsample.conv.weight" in p:
                idt = self.conv_bn(h, p[f"{pre}.downsample.conv.weight"], f"{pre}.downsample.bn", False, s, 0)
            else:
                idt = h
            h = F.relu(y + idt)
            downs.append(h)

        def out_block(i, t):
            return self.conv_bn(t, p[f"neck_3d.out_block_{i}.0.weight"], f"neck_3d.out_block_{i}.1", True)

        outs = [out_block(2, downs[2])]
        t = downs[2]
        for i in (1, 0):
            pre = f"neck_3d.up_block_{i + 1}"
            y = F.relu(self.bn(f"{pre}.1", F.conv_transpose3d(t, p[f"{pre}.0.weight"], stride=2), True))
            y = self.conv_bn(y, p[f"{pre}.3.weight"], f"{pre}.4", True)
            t = downs[i] + y
            outs.append(out_block(i, t))
        return outs[::-1]

    # ---- head (docs/reference.md, "Head: layers", "Head: target assignment", "Head: valid mask", "Head: losses")

    def head(self, levels):
        p = self.p
        outs = []
        for l, x in enumerate(levels):
            n = x.shape[2] * x.shape[3] * x.shape[4]

            def flat(t):
                return t.reshape(t.shape[1], n).T

            reg = F.conv3d(x, p["bbox_head.conv_reg.weight"], padding=1)
            dist = flat(torch.exp(reg * p[f"bbox_head.scales.{l}.scale"]))
            cls = flat(F.conv3d(x, p["bbox_head.conv_cls.weight"], p["bbox_head.conv_cls.bias"], padding=1))
            center = None
            if "bbox_head.conv_center.weight" in p:
                center = flat(F.conv3d(x, p["bbox_head.conv_center.weight"], padding=1))
            outs.append(dict(cls=cls, dist=dist, center=center, size=list(x.shape[2:])))
        return outs

    def head_loss(self, outs, count, origin, gt):
        hc = self.cfg["head"]
        v0 = self.cfg["volume"]["voxel_size"]
        pts, lv = [], []
        for l, o in enumerate(outs):
            pl = grid_points(origin.tolist(), o["size"], [v * 2**l for v in v0], torch.float64)
            pts.append(pl)
            lv.append(torch.full((pl.shape[0],), l))
        pts, lv = torch.cat(pts), torch.cat(lv)
        labels, tboxes, tctr = assign(
            pts, lv, 3, gt.to(torch.float64), hc["pts_assign_threshold"], hc["pts_center_threshold"]
        )
        n0 = outs[0]["size"]
        c0 = count.to(torch.float64).reshape(1, 1, *n0)
        valid = []
        for o in outs:
            r = c0 if o["size"] == n0 else F.interpolate(c0, size=o["size"], mode="trilinear", align_corners=False)
            valid.append(torch.round(r).reshape(-1) != 0)
        valid = torch.cat(valid)
        cls = torch.cat([o["cls"] for o in outs])
        dist = torch.cat([o["dist"] for o in outs])
        pos = valid & (labels >= 0)
        n_pos = max(float(pos.sum()), 1.0)
        losses = []
        if valid.any():
            logits = cls[valid]
            tg = torch.zeros_like(logits)
            lab = labels[valid]
            rows = torch.nonzero(lab >= 0).squeeze(1)
            tg[rows, lab[rows]] = 1.0
            cls_loss = sigmoid_focal_loss(logits, tg, alpha=0.25, gamma=2.0, reduction="sum") / (n_pos + F32_EPS)
        else:
            cls_loss = cls.sum() * 0.0
        losses.append(("cls_loss", cls_loss))
        center_loss = None
        if not pos.any():
            bbox_loss = dist.sum() * 0.0
            if outs[0]["center"] is not None:
                center_loss = outs[0]["center"].sum() * 0.0
        else:
            d = dist[pos]
            pp = pts[pos].to(self.dtype)
            pred = torch.cat([pp - d[:, [0, 2, 4]], pp + d[:, [1, 3, 5]]], 1)
            tgt = tboxes[pos].to(self.dtype)
            w = tctr[pos].to(self.dtype)
            iou = aligned_iou(pred, tgt)
            wsum = float(w.sum())
            bbox_loss = ((1.0 - iou) * w).sum() / (wsum + F32_EPS) if wsum > 0 else iou.sum() * 0.0
            if outs[0]["center"] is not None:
                c = torch.cat([o["center"] for o in outs])[pos].reshape(-1)
                center_loss = F.binary_cross_entropy_with_logits(c, w, reduction="sum") / (n_pos + F32_EPS)
        if center_loss is not None:
            losses.append(("center_loss", center_loss))
        losses.append(("bbox_loss", bbox_loss))
        return losses

    # ---- the pass --------------------------------------------------------------------------------------------

    def run(self):
        """Forward and backward: (activations, losses with the total last, gradients), each as (name, tensor)."""
        acts, losses, total = self.forward()
        total.backward()
        grads = [
            (f"grad.{n}", t.grad)
            for n, t in self.p.items()
            if torch.is_tensor(t) and t.requires_grad and t.grad is not None
        ]
        loss_list = [(f"loss.{n}", l.detach()) for n, l in losses] + [("loss.total", total.detach())]
        return acts, loss_list, grads

    def trainable_params(self):
        """(name, tensor) of every parameter that trains."""
        return [(n, t) for n, t in self.p.items() if torch.is_tensor(t) and t.requires_grad]

    def forward(self):
        """The training pass: (activations, named losses, their sum) (docs/trace-format.md, "Names, in order")."""
        cfg = self.cfg
        ti = self.t.get
        images = ti("input.images").to(self.dtype)
        colors = ti("input.colors").to(self.dtype)
        origin = ti("input.origin").to(self.dtype)
        P_img = ti("input.projection").to(self.dtype)
        gt = ti("input.gt_boxes")
        iw, ih = cfg["data"]["image_size"]
        hw = tuple(int(x) for x in self.t.meta["image_hw"].split()) if "image_hw" in self.t.meta else (ih, iw)
        acts = []
        with stage("fwd.backbone+fpn"):
            cs = self.backbone(images)
            p2 = self.fpn_p2(cs, hw)
        for i, c in enumerate(cs):
            acts.append((f"act.backbone.c{i + 2}", c))
        acts.append(("act.neck.p2", p2))
        with stage("fwd.volume"):
            vol = self.volume(p2, P_img, origin)
        if vol["offsets"] is not None:
            acts.append(("act.volume.peom.offsets", vol["offsets"]))
        acts.append(("act.volume.positions", vol["positions"]))
        acts.append(("act.volume.features", vol["features"]))
        nerf_losses = []
        features = vol["features"]
        nc = cfg.get("nerf")
        if nc is not None:
            nerf_p2 = p2.detach() if nc.get("detach_features", False) else p2
            feat_maps = F.conv2d(
                nerf_p2, self.p["mapping.weight"].reshape(*self.p["mapping.weight"].shape, 1, 1), self.p["mapping.bias"]
            )
            maps = (colors, feat_maps)
            nvol = vol
            if not nc.get("offset_gradient", True):
                nvol = {k: (v.detach() if torch.is_tensor(v) else v) for k, v in vol.items()}
                nvol["features"] = vol["features"]
            M = P_img[:, :3, :3]
            centers = -torch.linalg.solve(M, P_img[:, :3, 3].unsqueeze(-1)).squeeze(-1)
            with stage("fwd.nerf.voxel_opacity"):
                opacity, consistency = self.voxel_opacity(maps, nvol, dict(centers=centers))
            acts.append(("act.nerf.voxel_opacity", opacity))
            seen = nvol["positions"][nvol["count"] > 0].detach()
            with stage("fwd.nerf.render"):
                col, depth, z, nvs, dl = self.render(maps, P_img, hw, seen)
            acts += [("act.nerf.ray_rgb", col), ("act.nerf.ray_depth", depth), ("act.nerf.sample_depths", z)]
            nerf_losses.append(("nvs_loss", nvs))
            if nc.get("depth_loss", False):
                nerf_losses.append(("depth_loss", dl))
            if consistency is not None:
                nerf_losses.append(("opacity_loss", consistency * nc["oom_loss_weight"]))
            if nc.get("opacity_scaling", True):
                k = nc.get("gate_warmup_steps", 0)
                gate = opacity if k == 0 else opacity * 0.0 + 1.0  # step 0 of a warm-up: fully open
                features = features * gate.reshape(1, *cfg["volume"]["n_voxels"])
        with stage("fwd.neck_3d"):
            levels = self.neck3d(features.unsqueeze(0))
        for i, l in enumerate(levels):
            acts.append((f"act.neck_3d.out{i}", l))
        with stage("fwd.head"):
            outs = self.head(levels)
        for i, o in enumerate(outs):
            acts.append((f"act.bbox_head.level{i}.cls", o["cls"]))
            acts.append((f"act.bbox_head.level{i}.dist", o["dist"]))
            if o["center"] is not None:
                acts.append((f"act.bbox_head.level{i}.center", o["center"]))
        with stage("fwd.head"):
            losses = self.head_loss(outs, vol["count"], origin, gt) + nerf_losses
        total = losses[0][1]
        for _, l in losses[1:]:
            total = total + l
        return acts, losses, total


def aligned_iou(a, b):
    """Axis-aligned IoU of corner boxes, overlap / max(union, 1e-6) (mmdet3d's axis_aligned_iou_loss)."""
    ov = F.relu(torch.minimum(a[:, 3:], b[:, 3:]) - torch.maximum(a[:, :3], b[:, :3]))
    inter = ov[:, 0] * ov[:, 1] * ov[:, 2]
    va = (a[:, 3] - a[:, 0]) * (a[:, 4] - a[:, 1]) * (a[:, 5] - a[:, 2])
    vb = (b[:, 3] - b[:, 0]) * (b[:, 4] - b[:, 1]) * (b[:, 5] - b[:, 2])
    return inter / torch.clamp(va + vb - inter, min=1e-6)


def assign(pts, lv, n_levels, gt, assign_thr, center_thr):
    """FCAF3D / ImVoxelNet assignment (docs/reference.md, "Head: target assignment"), in f64 without gradient.
    pts (P, 3), lv (P,), gt (B, 7) -> labels (P,), target corners (P, 6), centreness (P,)."""
    P, B = pts.shape[0], gt.shape[0]
    if B == 0:
        return torch.full((P,), -1), torch.zeros(P, 6, dtype=torch.float64), torch.zeros(P, dtype=torch.float64)
    c, s = gt[:, :3], gt[:, 3:6]
    lo, hi = c - s / 2, c + s / 2
    x = pts.unsqueeze(1)  # (P, 1, 3)
    d = torch.stack(
        [
            x[..., 0] - lo[:, 0],
            hi[:, 0] - x[..., 0],
            x[..., 1] - lo[:, 1],
            hi[:, 1] - x[..., 1],
            x[..., 2] - lo[:, 2],
            hi[:, 2] - x[..., 2],
        ],
        -1,
    )  # (P, B, 6)
    inside = d.min(-1).values > 0
    best = []
    for b in range(B):
        counts = [int((inside[:, b] & (lv == l)).sum()) for l in range(n_levels)]
        f = next((l for l in range(n_levels) if counts[l] < assign_thr), None)
        best.append(max(f - 1, 0) if f is not None else n_levels - 1)
    best = torch.tensor(best)
    on_level = inside & (lv.unsqueeze(1) == best.unsqueeze(0))
    mn = torch.minimum(d[..., 0::2], d[..., 1::2])
    mx = torch.maximum(d[..., 0::2], d[..., 1::2])
    ctr_all = torch.sqrt((mn / mx).prod(-1))
    ctr = torch.where(on_level, ctr_all, torch.full_like(ctr_all, -1.0))
    srt = torch.sort(ctr, 0, descending=True).values
    thresh = srt[center_thr] if P > center_thr else torch.full((B,), -1.0, dtype=torch.float64)
    ok = on_level & (ctr > thresh.unsqueeze(0))
    vol = s.prod(-1)
    volm = torch.where(ok, vol.unsqueeze(0).expand(P, B), torch.full((P, B), 1e8, dtype=torch.float64))
    bmin = volm.argmin(1)  # first index on ties
    matched = ok.any(1) & (volm.min(1).values < 1e8)
    labels = torch.where(matched, gt[bmin, 6].to(torch.long), torch.full((P,), -1))
    db = d[torch.arange(P), bmin]  # (P, 6)
    boxes = torch.cat([pts - db[:, [0, 2, 4]], pts + db[:, [1, 3, 5]]], 1)
    centerness = torch.where(matched, ctr_all[torch.arange(P), bmin], torch.zeros(P, dtype=torch.float64))
    return labels, boxes, centerness


def run_trace(path_in: str, path_out: str, dtype=torch.float64) -> None:
    """Reads a trace, runs the port's pass on its inputs and parameters, and writes the port's trace."""
    tr = read_trace(path_in)
    torch.set_default_dtype(torch.float64)
    acts, losses, grads = Port(tr, dtype).run()
    write_trace(path_out, tr, acts, losses, grads)
