#!/usr/bin/env python3
"""CPU timings of Diffusion Policy's ConditionalUnet1D in plain PyTorch eager, to compare with the
Rust port (crates/core/src/bench.rs runs this script and prints the ratios).

The network is re-implemented compactly here with the same architecture, maths and op order as
diffusion_policy's `conditional_unet1d.py` (Chi et al., RSS 2023): sinusoidal step embedding (sin
first) + MLP, FiLM residual blocks (scale = first half), Downsample1d / Upsample1d, skip concat
[x, skip], final Conv1dBlock with 8 groups. No diffusion_policy install is needed.

Timings (median over --reps after --warmup untimed runs), torch.set_num_threads(--threads):
  forward_b1_ms : one no-grad forward at batch 1;
  ddim10_b1_ms  : a DDIM-10 action-chunk prediction at batch 1 (10 forwards + DDIM steps,
                  epsilon prediction, clip_sample, set_alpha_to_one, eta 0, squaredcos_cap_v2);
  train_b64_ms  : a training step at batch 64 (add_noise, forward, MSE, backward, AdamW step,
                  zero_grad(set_to_none)).
With --cpu-time the calling thread's CPU time is measured instead of wall-clock time (meaningful
with --threads 1, where every kernel and CPU autograd runs on the calling thread). With
--device cuda the network runs on the GPU and every timed call ends with torch.cuda.synchronize().
Prints one JSON object on stdout.
"""
import argparse, json, math, statistics, time
import torch
import torch.nn as nn
import torch.nn.functional as F


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, x):
        half = self.dim // 2
        emb = math.log(10000) / (half - 1)
        emb = torch.exp(torch.arange(half, device=x.device) * -emb)
        emb = x[:, None] * emb[None, :]
        return torch.cat((emb.sin(), emb.cos()), dim=-1)


class Conv1dBlock(nn.Module):
    def __init__(self, cin, cout, k, n_groups=8):
        super().__init__()
        self.block = nn.Sequential(nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(n_groups, cout), nn.Mish())

    def forward(self, x):
        return self.block(x)


class Downsample1d(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.conv = nn.Conv1d(d, d, 3, 2, 1)

    def forward(self, x):
        return self.conv(x)


class Upsample1d(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.conv = nn.ConvTranspose1d(d, d, 4, 2, 1)

    def forward(self, x):
        return self.conv(x)


class ResBlock(nn.Module):
    def __init__(self, cin, cout, cond_dim, k=3, n_groups=8, scale=False):
        super().__init__()
        self.blocks = nn.ModuleList([Conv1dBlock(cin, cout, k, n_groups), Conv1dBlock(cout, cout, k, n_groups)])
        self.out_channels, self.scale = cout, scale
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, cout * 2 if scale else cout), nn.Unflatten(-1, (-1, 1)))
        self.residual_conv = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x, cond):
        out = self.blocks[0](x)
        embed = self.cond_encoder(cond)
        if self.scale:
            embed = embed.reshape(embed.shape[0], 2, self.out_channels, 1)
            out = embed[:, 0, ...] * out + embed[:, 1, ...]
        else:
            out = out + embed
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, input_dim, global_cond_dim=None, diffusion_step_embed_dim=256, down_dims=(256, 512, 1024),
                 kernel_size=3, n_groups=8, cond_predict_scale=False):
        super().__init__()
        dims = [input_dim] + list(down_dims)
        dsed = diffusion_step_embed_dim
        self.diffusion_step_encoder = nn.Sequential(SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed))
        cond_dim = dsed + (global_cond_dim or 0)
        in_out = list(zip(dims[:-1], dims[1:]))
        R = lambda i, o: ResBlock(i, o, cond_dim, kernel_size, n_groups, cond_predict_scale)
        mid = dims[-1]
        self.mid_modules = nn.ModuleList([R(mid, mid), R(mid, mid)])
        self.down_modules = nn.ModuleList([
            nn.ModuleList([R(di, do), R(do, do), Downsample1d(do) if i < len(in_out) - 1 else nn.Identity()])
            for i, (di, do) in enumerate(in_out)])
        self.up_modules = nn.ModuleList([
            nn.ModuleList([R(do * 2, di), R(di, di), Upsample1d(di)])  # every up level upsamples (as DP)
            for (di, do) in reversed(in_out[1:])])
        self.final_conv = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size), nn.Conv1d(down_dims[0], input_dim, 1))

    def forward(self, sample, timestep, global_cond=None):
        sample = sample.transpose(1, 2)
        t = timestep
        if not torch.is_tensor(t):
            t = torch.tensor([t], dtype=torch.long, device=sample.device)
        elif t.dim() == 0:
            t = t[None].to(sample.device)
        t = t.expand(sample.shape[0])
        # The embedding's f32 sin/cos feed the first Linear in the network's dtype (bf16 runs).
        g = self.diffusion_step_encoder[1:](self.diffusion_step_encoder[0](t).to(sample.dtype))
        if global_cond is not None:
            g = torch.cat([g, global_cond], dim=-1)
        x, h = sample, []
        for r1, r2, down in self.down_modules:
            x = r2(r1(x, g), g)
            h.append(x)
            x = down(x)
        for m in self.mid_modules:
            x = m(x, g)
        for r1, r2, up in self.up_modules:
            x = torch.cat((x, h.pop()), dim=1)
            x = up(r2(r1(x, g), g))
        return self.final_conv(x).transpose(1, 2)


def squaredcos_alphas_cumprod(n=100, max_beta=0.999):
    f = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = torch.tensor([min(1 - f((i + 1) / n) / f(i / n), max_beta) for i in range(n)], dtype=torch.float32)
    return torch.cumprod(1.0 - betas, dim=0)


def ddim_step(acp, eps, t, x, n_train, n_inf):
    """diffusers DDIMScheduler.step, epsilon prediction, clip_sample, set_alpha_to_one, eta 0."""
    prev_t = t - n_train // n_inf
    a_t = acp[t]
    a_prev = acp[prev_t] if prev_t >= 0 else torch.tensor(1.0)
    b_t = 1 - a_t
    x0 = ((x - b_t ** 0.5 * eps) / a_t ** 0.5).clamp(-1.0, 1.0)
    return a_prev ** 0.5 * x0 + (1 - a_prev) ** 0.5 * eps


CLOCK = time.perf_counter_ns  # --cpu-time switches to time.thread_time_ns


SYNC = lambda: None  # --device cuda: torch.cuda.synchronize


def timed(fn, warmup, reps):
    for _ in range(warmup):
        fn()
    SYNC()
    ts = []
    for _ in range(reps):
        t0 = CLOCK()
        fn()
        SYNC()
        ts.append((CLOCK() - t0) * 1e-6)
    return statistics.median(ts), ts


def record(out, name, fn, warmup, reps):
    med, ts = timed(fn, warmup, reps)
    out[name + "_ms"], out[name + "_min_ms"], out[name + "_samples_ms"] = med, min(ts), ts


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--train-warmup", type=int, default=2)
    ap.add_argument("--train-reps", type=int, default=5)
    ap.add_argument("--dsed", type=int, default=128)
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--train-batch", type=int, default=64)
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--cpu-time", action="store_true", help="time the calling thread's CPU time (use with --threads 1)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"],
                    help="the network's and inputs' dtype for the inference timings (bfloat16: PyTorch's own bf16 kernels)")
    a = ap.parse_args()
    global CLOCK, SYNC
    if a.cpu_time:
        CLOCK = time.thread_time_ns
    dev = torch.device(a.device)
    if dev.type == "cuda":
        SYNC = torch.cuda.synchronize
    torch.set_default_device(dev)
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    net = ConditionalUnet1D(2, 40, a.dsed, (256, 512, 1024), 5, 8, True)
    n_params = sum(p.numel() for p in net.parameters())
    dtype = getattr(torch, a.dtype)
    if dtype != torch.float32:
        net = net.to(dtype)
        a.skip_train = True  # the training step is timed in f32 only
    acp = squaredcos_alphas_cumprod(100)
    out = {"impl": "pytorch-eager", "torch": torch.__version__, "threads": torch.get_num_threads(), "params": n_params,
           "dsed": a.dsed, "horizon": a.horizon, "train_batch": a.train_batch,
           "clock": "thread_cpu" if a.cpu_time else "wall", "device": str(dev), "dtype": a.dtype}

    x1 = torch.randn(1, a.horizon, 2, dtype=dtype)
    g1 = torch.randn(1, 40, dtype=dtype)
    with torch.no_grad():
        record(out, "forward_b1", lambda: net(x1, torch.tensor([50]), g1), a.warmup, a.reps)

        def ddim10():
            x = torch.randn(1, a.horizon, 2, dtype=dtype)
            for t in range(90, -1, -10):  # diffusers "leading" spacing for 10 of 100 steps
                eps = net(x, torch.tensor([t]), g1)
                x = ddim_step(acp, eps, t, x, 100, 10).to(dtype)
            return x

        record(out, "ddim10_b1", ddim10, a.warmup, a.reps)

    if not a.skip_train:
        opt = torch.optim.AdamW(net.parameters(), lr=1e-4, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)
        B = a.train_batch
        x0 = torch.randn(B, a.horizon, 2).clamp(-1, 1)
        noise = torch.randn(B, a.horizon, 2)
        ts = torch.randint(0, 100, (B,))
        gc = torch.randn(B, 40)

        def train_step():
            s = acp[ts].view(-1, 1, 1)
            noisy = s.sqrt() * x0 + (1 - s).sqrt() * noise
            loss = F.mse_loss(net(noisy, ts, gc), noise)
            loss.backward()
            opt.step()
            opt.zero_grad(set_to_none=True)
            return loss

        record(out, "train_b64", train_step, a.train_warmup, a.train_reps)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
