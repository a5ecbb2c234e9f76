"""ORBIT networks (paper Sec. II and appendix B). No training logic here."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from interface.orbit import gru_blas, gru_kernels
from interface.orbit.config import OrbitConfig
from interface.orbit.variants import variant_spec

MIN_STD = 1e-3
"""Floor on predicted standard deviations (numerical safety; paper silent)."""


class SparseDropout(nn.Module):
    """nn.Dropout (each element zeroed independently with probability p, the rest scaled by
    1 / (1 - p)) that draws ~p n random numbers instead of n.

    Why: torch's CPU Bernoulli sampler costs ~5 ns an element, and the value networks drop
    p = 0.01 of twelve 256 x 64 activations per IQL step, which made dropout ~30% of stage 2.
    The gaps between the zeroed positions of an i.i.d. Bernoulli(p) sequence are i.i.d.
    Geometric(p), so drawing the gaps gives exactly the same distribution.
    """

    def __init__(self, p: float):
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout probability must be in [0, 1), got {p}")
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        n, p = x.numel(), self.p
        chunk = self.gaps_per_draw(n)
        f64 = dict(dtype=torch.float64, device=x.device)
        positions = torch.empty(chunk, **f64).geometric_(p).cumsum_(0)  # 1-based
        while positions[-1].item() <= n:  # rare: draw more gaps
            more = torch.empty(chunk, **f64).geometric_(p).cumsum_(0)
            positions = torch.cat([positions, more.add_(positions[-1])])
        dropped = positions[positions <= n].long().sub_(1)
        return (x * (1.0 / (1.0 - p))).reshape(-1).index_fill(0, dropped, 0.0).view(x.shape)

    def gaps_per_draw(self, n: int) -> int:
        """Mean + 6 sd of the number of dropped elements: one draw suffices but ~1e-9 of the
        time."""
        return int(n * self.p + 6.0 * (n * self.p) ** 0.5) + 16

    def extra_repr(self) -> str:
        return f"p={self.p}"


def mlp(
    inp: int,
    hidden: tuple[int, ...],
    out: int,
    dropout: float = 0.0,
    dropout_first_only: bool = False,
) -> nn.Sequential:
    """Linear/ReLU stack; dropout after each hidden ReLU (or only the first)."""
    layers: list[nn.Module] = []
    d = inp
    for i, h in enumerate(hidden):
        layers += [nn.Linear(d, h), nn.ReLU()]
        if dropout > 0 and (i == 0 or not dropout_first_only):
            layers.append(SparseDropout(dropout))
        d = h
    layers.append(nn.Linear(d, out))
    return nn.Sequential(*layers)


def split_gaussian(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Last dim [mu, pre_std] -> (mu, std) with softplus + floor."""
    mu, pre = out.chunk(2, dim=-1)
    return mu, F.softplus(pre) + MIN_STD


def _packed_layout(x: torch.Tensor, lengths: torch.Tensor) -> tuple[np.ndarray, ...]:
    """Lengths, first row of each sequence and the longest-first order of packed rows x."""
    lens = lengths.to(torch.int64).numpy()
    if int(lens.sum()) != x.shape[0]:
        raise ValueError(
            f"packed GRU input has {x.shape[0]} rows but the lengths sum to {int(lens.sum())}"
        )
    start = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
    return lens, start, np.argsort(-lens, kind="stable")


class _PackedGRU(torch.autograd.Function):
    """One-layer GRU from h0 = 0 over packed sequences (x[valid] of a (B,T) mask of real steps,
    so sequence b is rows start[b] .. start[b] + lengths[b] - 1), with compiled forward and
    BPTT loops (interface/orbit/gru_kernels.py says why). The large matmuls (input gates,
    weight gradients) stay in torch. Work is proportional to the real steps, not to B x T.
    """

    @staticmethod
    def forward(ctx, x, lengths, w_ih, w_hh, b_ih, b_hh):
        lens, start, order = _packed_layout(x, lengths)
        gi = torch.addmm(b_ih, x, w_ih.t())
        out, *gates = gru_kernels.gru_forward(
            gi.detach().numpy(),
            w_hh.detach().t().contiguous().numpy(),
            b_hh.detach().numpy(),
            order,
            lens,
            start,
        )
        ctx.gates, ctx.order, ctx.lens, ctx.start = gates, order, lens, start
        out = torch.from_numpy(out)
        ctx.save_for_backward(x, w_ih, w_hh, out)  # autograd checks these are not changed in place
        return out

    @staticmethod
    def backward(ctx, grad_out):
        x, w_ih, w_hh, out = ctx.saved_tensors
        d_gh, d_gi = gru_kernels.gru_backward(
            grad_out.contiguous().numpy(),
            out.numpy(),
            *ctx.gates,
            w_hh.detach().numpy(),
            ctx.order,
            ctx.lens,
            ctx.start,
        )
        d_gh, d_gi = torch.from_numpy(d_gh), torch.from_numpy(d_gi)
        h_prev = torch.cat([out.new_zeros(1, out.shape[1]), out[:-1]])
        h_prev[torch.from_numpy(ctx.start[ctx.lens > 0])] = 0.0  # each sequence starts from h0 = 0
        return d_gi @ w_ih, None, d_gi.t() @ x, d_gh.t() @ h_prev, d_gi.sum(0), d_gh.sum(0)


def _compiled_loops(t: torch.Tensor) -> bool:
    """Whether _TimeMajorGRU's step loops run compiled (interface/orbit/gru_blas.py): float32
    on the CPU where torch links MKL (the weights are made contiguous for them)."""
    return t.dtype == torch.float32 and not t.is_cuda and gru_blas.available()


class _TimeMajorGRU(torch.autograd.Function):
    """The same packed 1-layer GRU for large H: rows are reordered time-major
    (sequences sorted by length, so the sequences still running at step t are one contiguous
    prefix, as in torch's PackedSequence) and each step is one (a_t, H) x (H, 3H) matmul on
    those a_t sequences only. Work is proportional to the real steps.

    At H = 512 the per-step matmuls are bound by reading W_hh (3 MB), not by the a_t <= 16 rows,
    so the loops keep everything else off the per-step path: the hidden biases of r and z are
    folded into the input gates, the forward writes each step's gates in place, and backward
    runs only dh's recurrence in the loop. Everything else in backward (the gate derivatives
    per unit dh, the input-gate gradients, the weight gradients as one matmul over every real
    step) is vectorised over all rows before or after it.

    The two step loops themselves run compiled where they can (`_compiled_loops`: one MKL
    sgemm and one compiled pass over the gates per step, interface/orbit/gru_blas.py), and
    otherwise in torch ops (`_forward_steps`, `_backward_steps`). They agree to float32
    rounding (tests/test_gru_time_major.py)."""

    @staticmethod
    def forward(ctx, x, lengths, w_ih, w_hh, b_ih, b_hh):
        lens, start, order = _packed_layout(x, lengths)
        H, N = w_hh.shape[1], x.shape[0]
        lens_sorted, start_sorted = lens[order], start[order]
        T = int(lens_sorted[0]) if len(lens) else 0
        active = [int((lens_sorted > t).sum()) for t in range(T)]
        perm = np.concatenate([start_sorted[:a] + t for t, a in enumerate(active)] or [[]])
        perm = torch.from_numpy(perm.astype(np.int64))
        offs = np.concatenate([[0], np.cumsum(active)]).astype(np.int64).tolist()
        # r and z see gi + gh, so their hidden biases join the input gates'; b_hn stays inside
        # r * (W_hn h + b_hn)
        bias = torch.cat([b_ih[: 2 * H] + b_hh[: 2 * H], b_ih[2 * H :]])
        gi = torch.addmm(bias, x[perm], w_ih.t())  # (N, 3H), time-major
        b_hn = b_hh[2 * H :]
        out, n = x.new_empty(N, H), x.new_empty(N, H)
        gh = x.new_empty(N, 3 * H)  # W_hh h_{t-1} (+ b_hn in the n block), kept for backward
        rz = x.new_empty(N, 2 * H)  # reset and update gates, kept for backward
        # the step layout as gru_blas takes it, kept for backward; None: the torch loops
        steps = None
        if _compiled_loops(x):
            w = (w_hh.detach().contiguous().numpy(), b_hn.detach().contiguous().numpy())
            steps = (np.asarray(active, np.int64), np.asarray(offs[:-1], np.int64))
            gru_blas.forward(gi.numpy(), *w, *steps, out.numpy(), n.numpy(), gh.numpy(), rz.numpy())
        else:
            _TimeMajorGRU._forward_steps(gi, w_hh.t().contiguous(), b_hn, active, out, n, gh, rz)
        ctx.save_for_backward(x, w_ih, w_hh, out, rz, n, gh, perm)
        ctx.active, ctx.offs, ctx.steps = active, offs, steps
        inv = torch.empty_like(perm)
        inv[perm] = torch.arange(N)
        return out[inv]  # back to the caller's row order

    @staticmethod
    def _forward_steps(gi, w_hh_t, b_hn, active, out, n, gh, rz) -> None:
        """The forward's step loop in torch ops (where gru_blas cannot run)."""
        H = w_hh_t.shape[0]
        # every step's views, made once (the loop is per-op overhead as much as matmul)
        steps = zip(
            out.split(active),
            n.split(active),
            gh.split(active),
            gh[:, : 2 * H].split(active),
            gh[:, 2 * H :].split(active),
            rz.split(active),
            rz[:, :H].split(active),
            rz[:, H:].split(active),
            gi[:, : 2 * H].split(active),
            gi[:, 2 * H :].split(active),
            strict=True,
        )
        hp = None
        for out_t, n_t, gh_t, gh_rz, gh_n, rz_t, r_t, z_t, gi_rz, gi_n in steps:
            if hp is not None:
                hp = hp[: len(out_t)]
                torch.mm(hp, w_hh_t, out=gh_t)
                gh_n += b_hn
                torch.add(gi_rz, gh_rz, out=rz_t)
            else:  # h_0 = 0
                gh_rz.zero_()
                gh_n.copy_(b_hn.expand_as(gh_n))
                rz_t.copy_(gi_rz)
            rz_t.sigmoid_()
            torch.addcmul(gi_n, r_t, gh_n, out=n_t)
            n_t.tanh_()
            if hp is not None:
                torch.lerp(n_t, hp, z_t, out=out_t)  # (1 - z) n + z h
            else:
                torch.mul(n_t, 1 - z_t, out=out_t)
            hp = out_t

    @staticmethod
    def backward(ctx, grad_out):
        x, w_ih, w_hh, out, rz, n, gh, perm = ctx.saved_tensors
        active, offs, H, N = ctx.active, ctx.offs, w_hh.shape[1], out.shape[0]
        # h_{t-1} of every time-major row (0 at t = 0): the rows of step t - 1's prefix
        a0 = active[0] if active else 0
        prev = torch.cat(
            [torch.arange(offs[t - 1], offs[t - 1] + a) for t, a in enumerate(active) if t]
            or [torch.zeros(0, dtype=torch.int64)]
        )
        h_prev = torch.cat([out.new_zeros(a0, H), out[prev]])
        r, z = rz[:, :H], rz[:, H:]
        d_npre = (1 - z) * (1 - n * n)  # d(gi_n + r gh_n) per unit dh, through tanh
        # d_gh per unit dh: [d_r, d_z, d_npre * r]; d_gi's first two blocks are the same
        k_gh = torch.cat([d_npre * gh[:, 2 * H :] * r * (1 - r), (h_prev - n) * z * (1 - z)], 1)
        k_gh = torch.cat([k_gh, d_npre * r], 1)
        dh_all = grad_out[perm]  # time-major copy; step t + 1's carry is added in place
        d_gh = dh_all.new_empty(N, 3 * H)
        if ctx.steps is not None:  # the forward ran compiled: so does this
            k_gh, rz = k_gh.contiguous(), rz.contiguous()
            gru_blas.backward(
                dh_all.numpy(),
                k_gh.numpy(),
                rz.numpy(),
                w_hh.detach().contiguous().numpy(),
                *ctx.steps,
                d_gh.numpy(),
            )
        else:
            _TimeMajorGRU._backward_steps(dh_all, d_gh, k_gh, z, w_hh, active)
        d_gi = torch.cat([d_gh[:, : 2 * H], dh_all * d_npre], 1)
        dx = torch.empty_like(x)
        dx[perm] = d_gi @ w_ih
        return dx, None, d_gi.t() @ x[perm], d_gh.t() @ h_prev, d_gi.sum(0), d_gh.sum(0)

    @staticmethod
    def _backward_steps(dh_all, d_gh, k_gh, z, w_hh, active) -> None:
        """The backward's dh recurrence in torch ops (where gru_blas cannot run)."""
        H = w_hh.shape[1]
        steps = list(
            zip(
                dh_all.split(active),
                d_gh.split(active),
                k_gh.split(active),
                z.split(active),
                strict=True,
            )
        )
        carry = None  # dL/dh_t flowing back from step t + 1, for its a_{t+1} sequences
        for t in range(len(steps) - 1, -1, -1):
            dh, d_gh_t, k_t, z_t = steps[t]
            if carry is not None:
                dh[: carry.shape[0]] += carry
            a = dh.shape[0]
            torch.mul(k_t.view(a, 3, H), dh.unsqueeze(1), out=d_gh_t.view(a, 3, H))
            carry = torch.addmm(dh * z_t, d_gh_t, w_hh) if t else None


COMPILED_GRU_MAX_HIDDEN = 128
"""Largest GRU hidden size that takes the compiled loops. Measured on the 2-core CPU, one
forward + backward of 16 sequences of 300 steps (benchmarks/bench_train.py has the stage
figures): H = 64 (navigation) 2.3 ms compiled vs ~17 ms before; H = 512 (lander, pushing)
390 ms compiled vs 289 ms for nn.GRU's own autograd, because there the per-step W_hh
matmul dominates and torch's BLAS does it faster than the one numba calls. Above it,
_TimeMajorGRU: H = 512, 16 sequences of 1-200 steps (1510 real of 3200), forward + backward
295-418 ms against 533-772 ms for nn.GRU on the padded grid (one run each at 1 and 2 threads,
same machine, same minute; gradients equal to 1e-6 relative: tests/test_gru_time_major.py)."""


def packed_gru(gru: nn.GRU, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Hidden states of a 1-layer `gru` from h0 = 0 over packed float32 CPU sequences:
    x (N,D) = x_grid[valid] with N = lengths.sum() -> (N,H) in the same rows."""
    weights = (gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0)
    if not x.is_cuda:  # both are CPU code
        if gru.hidden_size <= COMPILED_GRU_MAX_HIDDEN:
            return _PackedGRU.apply(x, lengths, *weights)
        return _TimeMajorGRU.apply(x, lengths.cpu(), *weights)
    B, T = len(lengths), int(lengths.max()) if len(lengths) else 0
    valid = torch.arange(T, device=x.device)[None, :] < lengths[:, None]
    grid, _ = gru(
        x.new_zeros(B, T, x.shape[1]).index_put((valid,), x)
    )  # padding comes last: causal
    return grid[valid]


class TrajectoryEncoder(nn.Module):
    """e_phi: (s_t, x_t) -> Linear -> ReLU [-> dropout] -> concat r_t -> GRU -> Linear -> (mu, std).

    Causal, so a padded batch needs no packing: outputs at t < T_b never see padding.
    """

    def __init__(self, cfg: OrbitConfig):
        super().__init__()
        self.embed = nn.Linear(cfg.state_dim + cfg.command_dim, cfg.traj_embed_hidden)
        self.dropout = SparseDropout(cfg.traj_dropout) if cfg.traj_dropout > 0 else nn.Identity()
        self.gru = nn.GRU(cfg.traj_embed_hidden + 1, cfg.traj_gru_hidden, batch_first=True)
        self.head = nn.Linear(cfg.traj_gru_hidden, 2 * cfg.latent_dim)

    def forward(
        self,
        states: torch.Tensor,
        commands: torch.Tensor,
        rewards: torch.Tensor,
        h0: torch.Tensor | None = None,
        lengths: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """states (B,T,sd), commands (B,T,cd), rewards (B,T) -> mu, std (B,T,k), last hidden.

        lengths (B,), when given, skips the work on padding (training, or any call that passes
        them); mu and std past a length are then 0 and softplus(0) (callers mask them out).
        """
        packed_ok = h0 is None and states.dtype == torch.float32
        if packed_ok and (torch.is_grad_enabled() or lengths is not None):
            return self._forward_packed(states, commands, rewards, lengths)
        e = self.dropout(F.relu(self.embed(torch.cat([states, commands], -1))))
        out, h = self.gru(torch.cat([e, rewards.unsqueeze(-1)], -1), h0)
        mu, std = split_gaussian(self.head(out))
        return mu, std, h

    def _forward_packed(self, states, commands, rewards, lengths):
        """Training: every layer on the real steps only (the GRU through packed_gru)."""
        B, T = rewards.shape
        if lengths is None:
            lengths = torch.full((B,), T, dtype=torch.int64, device=states.device)
        valid = torch.arange(T, device=states.device)[None, :] < lengths[:, None]
        e = self.dropout(F.relu(self.embed(torch.cat([states[valid], commands[valid]], -1))))
        out = packed_gru(self.gru, torch.cat([e, rewards[valid].unsqueeze(-1)], -1), lengths)
        head = self.head(out)
        grid = head.new_zeros(B, T, head.shape[1]).index_put(
            (valid,), head
        )  # padding: mu 0, std softplus(0)
        mu, std = split_gaussian(grid)
        has_steps = lengths > 0
        h = out.new_zeros(B, out.shape[1])
        h[has_steps] = out[(torch.cumsum(lengths, 0) - 1)[has_steps]]  # each sequence's last step
        return mu, std, h.unsqueeze(0)


class RewardDecoder(nn.Module):
    """d_psi(z_t, s_{t'+1}) -> logit of the user's success label r_{t'}."""

    def __init__(self, cfg: OrbitConfig):
        super().__init__()
        self.net = mlp(cfg.latent_dim + cfg.state_dim, (cfg.decoder_hidden,) * 2, 1)

        self.latent_dim = cfg.latent_dim

    def forward(self, z: torch.Tensor, next_states: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([z, next_states], -1)).squeeze(-1)

    def first_layer_parts(
        self, z: torch.Tensor, next_states: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The first Linear split as W_z z + (W_s s' + b): lets RPE broadcast over (t, t') pairs
        without materialising every concatenated pair (same numbers as forward)."""
        lin = self.net[0]
        w_z, w_s = lin.weight[:, : self.latent_dim], lin.weight[:, self.latent_dim :]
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
        self.factor = mlp(
            cfg.state_dim + cfg.command_dim, (cfg.hist_hidden, cfg.hist_hidden2), 2 * cfg.latent_dim
        )

    def factors(
        self, states: torch.Tensor, commands: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-step factors (..., k). The first Linear is applied as W_x x + W_s s + b, which
        is the Linear of the concatenation [s, x] without building it (a policy batch's
        windows are 256 x 30 x 130 floats: the copy cost more than the layer)."""
        first, sd = self.factor[0], states.shape[-1]
        h = F.linear(commands, first.weight[:, sd:], first.bias) + F.linear(
            states, first.weight[:, :sd]
        )
        return split_gaussian(self.factor[1:](h))

    @staticmethod
    def combine(
        mu: torch.Tensor, std: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """mu, std (..., W, k); mask (..., W) bool of real steps (>= 1 per row) -> posterior
        (..., k)."""
        prec = mask.unsqueeze(-1).to(mu.dtype) / std.pow(2)
        total = prec.sum(-2).clamp_min(1e-8)
        return (prec * mu).sum(-2) / total, total.rsqrt()

    def forward(self, states: torch.Tensor, commands: torch.Tensor, mask: torch.Tensor):
        mu, std = self.factors(states, commands)
        return self.combine(mu, std, mask)


class EnsembleLinear(nn.Module):
    """E independent Linear layers in one batched matmul: (E, B, inp) -> (E, B, out).

    Why: IQL's twin Q networks are tiny (4 -> 64 -> 64 -> 4 in navigation), so their cost is
    per-op overhead; one baddbmm for both halves their forward and backward ops (the same
    device as CORL's VectorizedLinear). Each member is initialised like nn.Linear.
    """

    def __init__(self, inp: int, out: int, ensemble: int):
        super().__init__()
        bound = 1.0 / inp**0.5  # nn.Linear's default init bound, for weight and bias
        self.weight = nn.Parameter(torch.empty(ensemble, inp, out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(ensemble, 1, out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class QNetwork(nn.Module):
    """Q(s, . ; z_tau) for all discrete actions; twin heads (IQL's clipped double Q), computed
    together as a 2-member ensemble (EnsembleLinear says why)."""

    def __init__(self, cfg: OrbitConfig, cond_dim: int):
        super().__init__()
        dims = [cfg.state_dim + cond_dim, cfg.value_hidden, cfg.value_hidden, cfg.n_actions]
        layers: list[nn.Module] = []
        for i in range(3):  # same layout as mlp(): Linear, ReLU, Dropout, ..., Linear
            layers.append(EnsembleLinear(dims[i], dims[i + 1], 2))
            if i < 2:
                layers.append(nn.ReLU())
                if cfg.value_dropout > 0:
                    layers.append(SparseDropout(cfg.value_dropout))
        self.net = nn.Sequential(*layers)
        self.sigmoid = cfg.value_sigmoid
        self._register_load_state_dict_pre_hook(self._from_separate_heads)

    def forward(
        self, states: torch.Tensor, cond: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([states, cond], -1)
        q = self.net(x.expand(2, *x.shape))
        if self.sigmoid:
            q = torch.sigmoid(q)
        return q[0], q[1]

    @staticmethod
    def _from_separate_heads(state_dict, prefix, *args) -> None:
        """Checkpoints written before the ensemble kept q1 and q2 as two mlp()s: stack them."""
        for key in [k for k in state_dict if k.startswith(prefix + "q1.")]:
            layer, kind = key[len(prefix) + 3 :].rsplit(".", 1)
            w1, w2 = state_dict.pop(key), state_dict.pop(f"{prefix}q2.{layer}.{kind}")
            stacked = (
                torch.stack([w1.t(), w2.t()])
                if kind == "weight"
                else torch.stack([w1, w2])[:, None]
            )
            state_dict[f"{prefix}net.{layer}.{kind}"] = stacked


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
        self.net = mlp(
            cfg.state_dim + cond_dim, (cfg.policy_hidden,) * 2, cfg.n_actions, cfg.policy_dropout
        )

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
    return cfg.command_dim if variant_spec(cfg).acts_on == "command" else cfg.latent_dim
