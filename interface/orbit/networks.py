"""ORBIT networks (paper Sec. II and appendix B). No training logic here."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from interface.orbit.config import OrbitConfig

MIN_STD = 1e-3
"""Floor on predicted standard deviations (numerical safety; paper silent)."""


def mlp(inp: int, hidden: tuple[int, ...], out: int, dropout: float = 0.0,
        dropout_first_only: bool = False) -> nn.Sequential:
    """Linear/ReLU stack; dropout after each hidden ReLU (or only the first)."""
    layers: list[nn.Module] = []
    d = inp
    for i, h in enumerate(hidden):
        layers += [nn.Linear(d, h), nn.ReLU()]
        if dropout > 0 and (i == 0 or not dropout_first_only):
            layers.append(nn.Dropout(dropout))
        d = h
    layers.append(nn.Linear(d, out))
    return nn.Sequential(*layers)


def split_gaussian(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Last dim [mu, pre_std] -> (mu, std) with softplus + floor."""
    mu, pre = out.chunk(2, dim=-1)
    return mu, F.softplus(pre) + MIN_STD


class _GRUSequence(torch.autograd.Function):
    """One-layer batch-first GRU over a whole sequence from h0 = 0, with a hand-written BPTT.

    Why: the trajectory encoder is the slowest part of pretraining and of every fine-tuning
    update, and autograd through nn.GRU on CPU records many small ops per time step and forms
    the weight gradients one step at a time. Here the forward pass is the fused native GRU
    (no graph), the gates are recomputed for all steps at once from its outputs, the backward
    loop does ~10 small ops per step, and the weight gradients are a few large matmuls. Same
    maths as nn.GRU (tests/test_orbit_training.py checks outputs and gradients against it).
    """

    @staticmethod
    def forward(ctx, x, w_ih, w_hh, b_ih, b_hh):
        h0 = x.new_zeros(1, x.shape[0], w_hh.shape[1])
        out, _ = torch._VF.gru(x, h0, [w_ih, w_hh, b_ih, b_hh], True, 1, 0.0, False, False, True)
        ctx.save_for_backward(x, w_ih, w_hh, b_ih, b_hh, out)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        x, w_ih, w_hh, b_ih, b_hh, out = ctx.saved_tensors
        B, T, D = x.shape
        H = w_hh.shape[1]
        h_prev = torch.cat([out.new_zeros(B, 1, H), out[:, :-1]], 1)  # (B,T,H)
        gi = torch.addmm(b_ih, x.reshape(B * T, D), w_ih.t()).view(B, T, 3 * H)
        gh = torch.addmm(b_hh, h_prev.reshape(B * T, H), w_hh.t()).view(B, T, 3 * H)
        rz = torch.sigmoid(gi[..., :2 * H] + gh[..., :2 * H])
        r, z = rz[..., :H], rz[..., H:]
        gh_n = gh[..., 2 * H:]
        n = torch.tanh(gi[..., 2 * H:] + r * gh_n)
        # h_t = n + z (h_{t-1} - n): per-step coefficients, computed for all t at once
        c_n = (1 - z) * (1 - n * n)            # dh -> d(pre-tanh n)
        c_z = (h_prev - n) * z * (1 - z)       # dh -> d(pre-sigmoid z)
        c_r = gh_n * r * (1 - r)               # d(pre-tanh n) -> d(pre-sigmoid r)
        # The loop runs in numpy: its per-op overhead is ~10x below torch's on these small
        # (B, H) blocks, and the loop is T steps of a handful of such ops.
        c_n, c_z, c_r, r_t, z_t, g_t = (v.detach().transpose(0, 1).contiguous().numpy()
                                        for v in (c_n, c_z, c_r, r, z, grad_out))
        w = w_hh.detach().numpy()
        d_gh_np = np.empty((T, B, 3 * H), dtype=c_n.dtype)
        d_n_np = np.empty((T, B, H), dtype=c_n.dtype)
        dh = np.zeros((B, H), dtype=c_n.dtype)
        for t in range(T - 1, -1, -1):
            dh += g_t[t]
            dn = np.multiply(dh, c_n[t], out=d_n_np[t])
            np.multiply(dn, c_r[t], out=d_gh_np[t, :, :H])
            np.multiply(dh, c_z[t], out=d_gh_np[t, :, H:2 * H])
            np.multiply(dn, r_t[t], out=d_gh_np[t, :, 2 * H:])
            dh = dh * z_t[t] + d_gh_np[t] @ w
        d_gh, d_n = torch.from_numpy(d_gh_np), torch.from_numpy(d_n_np)
        d_gh = d_gh.transpose(0, 1).reshape(B * T, 3 * H)
        d_gi = torch.cat([d_gh[:, :2 * H], d_n.transpose(0, 1).reshape(B * T, H)], 1)
        dx = (d_gi @ w_ih).view(B, T, D)
        return (dx, d_gi.t() @ x.reshape(B * T, D), d_gh.t() @ h_prev.reshape(B * T, H),
                d_gi.sum(0), d_gh.sum(0))


def gru_sequence(gru: nn.GRU, x: torch.Tensor) -> torch.Tensor:
    """All hidden states of a 1-layer batch-first `gru` from h0 = 0: (B,T,D) -> (B,T,H)."""
    return _GRUSequence.apply(x, gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0)


class TrajectoryEncoder(nn.Module):
    """e_phi: (s_t, x_t) -> Linear -> ReLU [-> dropout] -> concat r_t -> GRU -> Linear -> (mu, std).

    Causal, so a padded batch needs no packing: outputs at t < T_b never see padding.
    """

    def __init__(self, cfg: OrbitConfig):
        super().__init__()
        self.embed = nn.Linear(cfg.state_dim + cfg.command_dim, cfg.traj_embed_hidden)
        self.dropout = nn.Dropout(cfg.traj_dropout) if cfg.traj_dropout > 0 else nn.Identity()
        self.gru = nn.GRU(cfg.traj_embed_hidden + 1, cfg.traj_gru_hidden, batch_first=True)
        self.head = nn.Linear(cfg.traj_gru_hidden, 2 * cfg.latent_dim)

    def forward(self, states: torch.Tensor, commands: torch.Tensor, rewards: torch.Tensor,
                h0: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """states (B,T,sd), commands (B,T,cd), rewards (B,T) -> mu, std (B,T,k), last hidden."""
        e = self.dropout(F.relu(self.embed(torch.cat([states, commands], -1))))
        inp = torch.cat([e, rewards.unsqueeze(-1)], -1)
        if h0 is None and torch.is_grad_enabled():  # training: the fast hand-written BPTT
            out = gru_sequence(self.gru, inp)
            h = out[:, -1].unsqueeze(0)
        else:
            out, h = self.gru(inp, h0)
        mu, std = split_gaussian(self.head(out))
        return mu, std, h


class RewardDecoder(nn.Module):
    """d_psi(z_t, s_{t'+1}) -> logit of the user's success label r_{t'}."""

    def __init__(self, cfg: OrbitConfig):
        super().__init__()
        self.net = mlp(cfg.latent_dim + cfg.state_dim, (cfg.decoder_hidden,) * 2, 1)

        self.latent_dim = cfg.latent_dim

    def forward(self, z: torch.Tensor, next_states: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([z, next_states], -1)).squeeze(-1)

    def first_layer_parts(self, z: torch.Tensor, next_states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The first Linear split as W_z z + (W_s s' + b): lets RPE broadcast over (t, t') pairs
        without materialising every concatenated pair (same numbers as forward)."""
        lin = self.net[0]
        w_z, w_s = lin.weight[:, : self.latent_dim], lin.weight[:, self.latent_dim:]
        return z @ w_z.T, next_states @ w_s.T + lin.bias

    def from_first_layer(self, h: torch.Tensor) -> torch.Tensor:
        """Rest of the MLP applied to a first-layer pre-activation."""
        for layer in list(self.net)[1:]:
            h = layer(h)
        return h.squeeze(-1)


class HistoryEncoder(nn.Module):
    """e_eta: permutation-invariant product of Gaussian factors over a window of (s_i, x_i).

    Each step gives N(mu_i, std_i^2); the posterior is their product (PEARL-style, no prior
    factor): precision = sum 1/std_i^2, mean = sum(mu_i/std_i^2) / precision.
    """

    def __init__(self, cfg: OrbitConfig):
        super().__init__()
        self.factor = mlp(cfg.state_dim + cfg.command_dim, (cfg.hist_hidden, cfg.hist_hidden2),
                          2 * cfg.latent_dim)

    def factors(self, states: torch.Tensor, commands: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return split_gaussian(self.factor(torch.cat([states, commands], -1)))

    @staticmethod
    def combine(mu: torch.Tensor, std: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """mu, std (..., W, k); mask (..., W) bool of real steps (>= 1 per row) -> posterior (..., k)."""
        prec = mask.unsqueeze(-1).to(mu.dtype) / std.pow(2)
        total = prec.sum(-2).clamp_min(1e-8)
        return (prec * mu).sum(-2) / total, total.rsqrt()

    def forward(self, states: torch.Tensor, commands: torch.Tensor, mask: torch.Tensor):
        mu, std = self.factors(states, commands)
        return self.combine(mu, std, mask)


class QNetwork(nn.Module):
    """Q(s, . ; z_tau) for all discrete actions; twin heads (IQL's clipped double Q)."""

    def __init__(self, cfg: OrbitConfig, cond_dim: int):
        super().__init__()
        h = (cfg.value_hidden,) * 2
        self.q1 = mlp(cfg.state_dim + cond_dim, h, cfg.n_actions, cfg.value_dropout)
        self.q2 = mlp(cfg.state_dim + cond_dim, h, cfg.n_actions, cfg.value_dropout)
        self.sigmoid = cfg.value_sigmoid

    def forward(self, states: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([states, cond], -1)
        q1, q2 = self.q1(x), self.q2(x)
        if self.sigmoid:
            q1, q2 = torch.sigmoid(q1), torch.sigmoid(q2)
        return q1, q2


class VNetwork(nn.Module):
    """V(s ; z_tau)."""

    def __init__(self, cfg: OrbitConfig, cond_dim: int):
        super().__init__()
        self.v = mlp(cfg.state_dim + cond_dim, (cfg.value_hidden,) * 2, 1, cfg.value_dropout)
        self.sigmoid = cfg.value_sigmoid

    def forward(self, states: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        v = self.v(torch.cat([states, cond], -1)).squeeze(-1)
        return torch.sigmoid(v) if self.sigmoid else v


class Policy(nn.Module):
    """pi_theta(a | s_t ; cond): categorical over discrete actions."""

    def __init__(self, cfg: OrbitConfig, cond_dim: int):
        super().__init__()
        self.net = mlp(cfg.state_dim + cond_dim, (cfg.policy_hidden,) * 2, cfg.n_actions,
                       cfg.policy_dropout)

    def forward(self, states: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([states, cond], -1))


class Discriminator(nn.Module):
    """Pushing only: is latent z from a successful trajectory? (2 x 32 MLP, App. C)."""

    def __init__(self, cfg: OrbitConfig):
        super().__init__()
        self.net = mlp(cfg.latent_dim, (32, 32), 1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z).squeeze(-1)


def value_cond_dim(cfg: OrbitConfig) -> int:
    """What Q/V/pi are conditioned on besides s: z (ORBIT variants) or x_t (vanilla IQL)."""
    return cfg.command_dim if cfg.variant == "vanilla_iql" else cfg.latent_dim
