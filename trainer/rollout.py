"""Batched rollout: many particles x many noise draws write their digit at once.

For particle p and noise draw r (B = n * R trajectories), step i = 1..k:
    h_i    = GRUCell(p_{i-1}, h_{i-1})            (Eq. 9; h_0 = h0_mean + h0_std * eps_r)
    mu_i   = sigmoid(W_fc h_i + b_fc)              (Eq. 10)
    Q_i    = T * clip(mu_i + point_std * e_{r,i}, 0, 1)   (Eqs. 11-12, as the runtime samples)
    p_i    = writer(p_{i-1}, segment Q_{i-1} -> Q_i)      (Q_1 only places the brush: p_1 = p_0)

The input projection W_ih p is linear in the canvas and the canvas changes only near the newest
segment, so instead of a dense [784 x 84] product per particle per step (which would stream every
particle's 263 KB W_ih from memory k times per generation) the rollout keeps gi = b_ih + W_ih p and
adds W_ih (p_i - p_{i-1}) by gathering only the rows of W_ih at the pixels that changed.
All particles share the noise draws of a generation (common random numbers).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from runtime.digits import HIDDEN

from . import native
from .gru import GATES, INPUT, LAYOUT, PARAM_COUNT
from .writer import BatchCanvas, WriterConfig, blur, segments_due


@dataclass
class Noise:
    """The random numbers of one evaluation round, shared by every particle evaluated in it."""

    h0_eps: torch.Tensor  # [R, 28]
    point_eps: torch.Tensor  # [R, k, 3]
    target_idx: torch.Tensor  # [R] long, which training image is the shape target of draw r
    width_scale: torch.Tensor | None = None  # [R]
    point_jitter: torch.Tensor | None = None  # [R, k, 2] paper px
    pixel_noise: torch.Tensor | None = None  # [R, 784]

    @property
    def draws(self) -> int:
        return self.h0_eps.shape[0]


def make_noise(gen: torch.Generator, draws: int, k: int, n_targets: int, writer: WriterConfig) -> Noise:
    """Draw one round of noise from ``gen`` (deterministic given its state)."""
    rnd = writer.randomisation
    noise = Noise(
        h0_eps=torch.randn(draws, HIDDEN, generator=gen),
        point_eps=torch.randn(draws, k, 3, generator=gen),
        target_idx=torch.randint(0, n_targets, (draws,), generator=gen),
    )
    if rnd.width_jitter > 0:
        noise.width_scale = 1.0 + rnd.width_jitter * (2 * torch.rand(draws, generator=gen) - 1)
    if rnd.point_jitter_px > 0:
        noise.point_jitter = rnd.point_jitter_px * torch.randn(draws, k, 2, generator=gen)
    if rnd.pixel_noise > 0:
        noise.pixel_noise = rnd.pixel_noise * torch.randn(draws, INPUT, generator=gen)
    return noise


@dataclass
class Rollout:
    traj: torch.Tensor  # [n, R, k, 3] commanded points, paper units
    image: torch.Tensor  # [n, R, 784] final observed image
    frames: torch.Tensor | None = None  # [n, R, k, 784] observed image after each step (record=True)


def _observe(canvas: torch.Tensor, writer: WriterConfig, noise: Noise, n: int) -> torch.Tensor:
    """What the camera reports: [B, 784] from the writer's [B, 28, 28] coverage."""
    img = blur(canvas, writer.randomisation.blur_sigma_px).reshape(canvas.shape[0], INPUT)
    if noise.pixel_noise is not None:
        img = (img.view(n, -1, INPUT) + noise.pixel_noise[None]).view(-1, INPUT)
    return img


def rollout(swarm: torch.Tensor, idx: torch.Tensor | None, noise: Noise, h0_mean: torch.Tensor,
            h0_std: torch.Tensor, point_std: torch.Tensor, T: torch.Tensor, k: int, writer: WriterConfig,
            record: bool = False, threads: int = 1, use_native: bool | None = None) -> Rollout:
    """Roll out particles ``swarm[idx]`` (all rows if idx is None) under ``noise``. No autograd.

    The native kernel (render + incremental projection fused) is used when it is built and the writer
    has no blur or pixel noise (those make the image change non-local); otherwise the torch path.
    """
    if use_native is None:
        rnd = writer.randomisation
        use_native = native.available() and rnd.blur_sigma_px == 0 and rnd.pixel_noise == 0
    with torch.no_grad():
        if use_native:
            return _rollout_native(swarm, idx, noise, h0_mean, h0_std, point_std, T, k, writer, record, threads)
        return _rollout(swarm, idx, noise, h0_mean, h0_std, point_std, T, k, writer, record)


def _rollout_native(swarm, idx, noise, h0_mean, h0_std, point_std, T, k, writer, record, threads) -> Rollout:
    if swarm.dim() != 2 or swarm.shape[1] != PARAM_COUNT:
        raise ValueError(f"swarm must be [N, {PARAM_COUNT}], got {tuple(swarm.shape)}")
    if idx is None:
        idx = torch.arange(swarm.shape[0])
    n, R = idx.numel(), noise.draws
    if noise.point_eps.shape[1] != k:
        raise ValueError(f"noise has {noise.point_eps.shape[1]} steps, the digit has k={k}")
    traj, img, frames = native.rollout_fused(
        swarm.float().contiguous(), idx, h0_mean + h0_std * noise.h0_eps, noise.point_eps, point_std, T,
        noise.width_scale, noise.point_jitter, writer.pen, writer.supersample, record, threads,
        curve_samples=0 if writer.curve.kind == "polyline" else writer.curve.samples)
    return Rollout(traj=traj.view(n, R, k, 3), image=img.view(n, R, INPUT),
                   frames=None if frames is None else frames.view(n, R, k, INPUT))


def _rollout(swarm, idx, noise, h0_mean, h0_std, point_std, T, k, writer, record) -> Rollout:
    if swarm.dim() != 2 or swarm.shape[1] != PARAM_COUNT:
        raise ValueError(f"swarm must be [N, {PARAM_COUNT}], got {tuple(swarm.shape)}")
    if idx is None:
        idx = torch.arange(swarm.shape[0])
    n, R = idx.numel(), noise.draws
    B = n * R
    L = LAYOUT
    # Gather only the small per-particle blocks; W_ih (96% of a particle) is read in place.
    small = swarm[:, L.w_hh[0]:][idx]
    o = L.w_hh[0]
    w_hh = small[:, L.w_hh[0] - o:L.w_hh[1] - o].reshape(n, HIDDEN, GATES)
    b_ih = small[:, L.b_ih[0] - o:L.b_ih[1] - o]
    b_hh = small[:, L.b_hh[0] - o:L.b_hh[1] - o]
    w_fc = small[:, L.w_fc[0] - o:L.w_fc[1] - o].reshape(n, HIDDEN, 3)
    b_fc = small[:, L.b_fc[0] - o:L.b_fc[1] - o]
    # W_ih of every particle as a view [N, 784, 84]; trajectory b belongs to particle owner[b].
    w_ih = swarm[:, L.w_ih[0]:L.w_ih[1]].view(swarm.shape[0], INPUT, GATES)
    owner = idx.repeat_interleave(R)  # [B]

    h = (h0_mean + h0_std * noise.h0_eps)[None].expand(n, R, HIDDEN).contiguous()  # [n, R, 28]
    gi = b_ih[:, None, :].expand(n, R, GATES).contiguous().view(B, GATES)
    canvas = BatchCanvas(B, writer, None if noise.width_scale is None else noise.width_scale.repeat(n))
    obs = torch.zeros(B, INPUT)
    if noise.pixel_noise is not None:
        obs = _observe(canvas.image(), writer, noise, n)
        _add_projection(gi, obs, w_ih, owner)
    traj = torch.empty(n, R, k, 3)
    frames = torch.empty(n, R, k, INPUT) if record else None
    drawn = torch.empty(B, k, 3)  # where the pen actually goes (commanded + jitter)
    inked = torch.zeros(B, k, dtype=torch.bool)
    for i in range(k):
        gh = torch.baddbmm(b_hh[:, None, :], h, w_hh)  # [n, R, 84]
        gi3 = gi.view(n, R, GATES)
        r = torch.sigmoid(gi3[..., :HIDDEN] + gh[..., :HIDDEN])
        z = torch.sigmoid(gi3[..., HIDDEN:2 * HIDDEN] + gh[..., HIDDEN:2 * HIDDEN])
        c = torch.tanh(gi3[..., 2 * HIDDEN:] + r * gh[..., 2 * HIDDEN:])
        h = torch.lerp(c, h, z)  # (1 - z) * c + z * h
        mean = torch.sigmoid(torch.baddbmm(b_fc[:, None, :], h, w_fc))  # [n, R, 3]
        q = T * (mean + point_std * noise.point_eps[:, i]).clamp(0.0, 1.0)
        traj[:, :, i] = q
        _place(drawn, inked, q.reshape(B, 3), i, noise, n, writer.pen.contact_z)
        due = segments_due(i, k, writer.curve)
        if due:
            for j in due:
                img = canvas.draw_segment(drawn, inked, j)
            new_obs = _observe(img, writer, noise, n)
            if i < k - 1:  # the last image feeds no further step
                _add_projection(gi, new_obs - obs, w_ih, owner)
            obs = new_obs
        if frames is not None:
            frames[:, :, i] = obs.view(n, R, INPUT)
    return Rollout(traj=traj, image=obs.view(n, R, INPUT), frames=frames)


def _place(drawn: torch.Tensor, inked: torch.Tensor, q: torch.Tensor, i: int, noise, n: int, contact_z: float) -> None:
    """Point i of every trajectory where the pen actually goes (commanded + jitter), and whether it inks."""
    drawn[:, i] = q
    if noise.point_jitter is not None:
        drawn[:, i, :2] += noise.point_jitter[:, i].repeat(n, 1)
    if i > 0:  # step 1 only places the brush
        inked[:, i] = drawn[:, i, 2] < contact_z


def _add_projection(gi: torch.Tensor, delta: torch.Tensor, w_ih: torch.Tensor, owner: torch.Tensor) -> None:
    """gi[b] += W_ih[owner[b]] @ delta[b], touching only the pixels where delta is non-zero."""
    b, pix = delta.nonzero(as_tuple=True)
    if b.numel() == 0:
        return
    contrib = w_ih[owner[b], pix] * delta[b, pix][:, None]
    gi.index_add_(0, b, contrib)


def dense_rollout_reference(flat: torch.Tensor, noise: Noise, h0_mean: torch.Tensor, h0_std: torch.Tensor,
                            point_std: torch.Tensor, T: torch.Tensor, k: int, writer: WriterConfig) -> Rollout:
    """The same computation for one particle through torch.nn.GRUCell and a dense input (for tests)."""
    from .gru import to_module

    m = to_module(flat)
    R = noise.draws
    with torch.no_grad():
        h = h0_mean + h0_std * noise.h0_eps
        canvas = BatchCanvas(R, writer, noise.width_scale)
        obs = _observe(canvas.image(), writer, noise, 1) if noise.pixel_noise is not None else torch.zeros(R, INPUT)
        traj = torch.empty(1, R, k, 3)
        drawn = torch.empty(R, k, 3)
        inked = torch.zeros(R, k, dtype=torch.bool)
        for i in range(k):
            mean, h = m(obs, h)
            q = T * (mean + point_std * noise.point_eps[:, i]).clamp(0.0, 1.0)
            traj[0, :, i] = q
            drawn[:, i] = q
            if noise.point_jitter is not None:
                drawn[:, i, :2] += noise.point_jitter[:, i]
            if i > 0:
                inked[:, i] = drawn[:, i, 2] < writer.pen.contact_z
            for j in segments_due(i, k, writer.curve):
                obs = _observe(canvas.draw_segment(drawn, inked, j), writer, noise, 1)
    return Rollout(traj=traj, image=obs.view(1, R, INPUT))


