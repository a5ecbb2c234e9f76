"""Offline pretraining, Alg. 1 lines 1-3, top to bottom (plus the baselines and ablations).

Stage 1  e_phi, d_psi  <- RPE + NDA + beta1 VIB         (train_trajectory_encoder)
Stage 2  Q, V          <- IQL on (s, a; e_phi(tau))      (train_values)
Stage 3  pi, e_eta     <- AWR + beta3 VIB                (train_policy)

Variants change one thing each; `pretrain` reads what from their spec
(interface/orbit/variants.py).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path

import torch
from tqdm import tqdm

from interface.dataset import TrajectoryDataset
from interface.orbit import encoder_kernel, iql_kernel
from interface.orbit import losses as L
from interface.orbit.agent import OrbitAgent, uses_history_encoder
from interface.orbit.config import OrbitConfig
from interface.orbit.data import TrajectoryTensors
from interface.orbit.variants import variant_spec


class JsonlLogger:
    """Appends one JSON object per line (losses every `log_every` steps); None path = no file."""

    def __init__(self, path: str | Path | None):
        self.path = Path(path) if path else None
        self.t0 = time.time()
        if self.path:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text("")

    def log(self, stage: str, step: int, **values: float) -> None:
        if not self.path:
            return
        rec = {"stage": stage, "step": step, "time_s": round(time.time() - self.t0, 2)}
        rec.update({k: float(v) for k, v in values.items()})
        with self.path.open("a") as f:
            f.write(json.dumps(rec) + "\n")


def resolve_device(device: str, here: bool = True) -> str:
    """ "auto" -> "cuda" if torch sees a GPU, else "cpu"; "cpu" and "cuda[:k]" as they are.

    here=False only checks the name (a sweep whose tasks run on other machines)."""
    if device not in ("auto", "cpu", "cuda") and not device.startswith("cuda:"):
        raise ValueError(f"device must be auto, cpu or cuda, got {device!r}")
    if not here:
        return device
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asked for, but torch sees no CUDA device")
    return device


def cosine(total: int) -> Callable[[int], float]:
    """LambdaLR factor: cosine from 1 to 0 over `total` steps (then stays at 0)."""
    return lambda step: 0.5 * (1.0 + math.cos(math.pi * min(step, total) / max(total, 1)))


def soft_update(target: torch.nn.Module, source: torch.nn.Module, tau: float) -> None:
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


# ---------------------------------------------------------------- stage 1
def encoder_loss(
    agent: OrbitAgent,
    batch: TrajectoryTensors,
    cfg: OrbitConfig,
    gen: torch.Generator,
    use_nda: bool,
) -> tuple[torch.Tensor, dict, torch.Tensor, torch.Tensor]:
    """RPE (+ NDA) + beta1 VIB on one batch of trajectories. Returns loss, logs, z, valid mask
    (logs["_mu"], logs["_std"] carry the posterior, logs["_rpe"], logs["_vib"] the two terms as
    tensors, for callers that need them)."""
    mu, std, _ = agent.traj_encoder(
        batch.states, batch.commands, batch.labels, lengths=batch.lengths
    )
    z = mu + std * torch.randn(mu.shape, generator=gen, device=mu.device)
    valid = torch.arange(batch.t_max, device=mu.device)[None, :] < batch.lengths[:, None]
    terms = L.rpe_pair_terms(
        agent.decoder,
        z,
        batch.next_states,
        batch.labels,
        batch.lengths,
        use_nda,
        cfg.rpe_pairs_per_step,
        gen,
    )
    rpe = L.combine_rpe_terms(terms, cfg.rpe_weighting)
    vib = L.vib_loss(mu, std, valid)
    loss = rpe + cfg.beta1 * vib
    logs = {f"rpe_{k}": v.item() for k, v in terms.items()}
    logs["vib"] = vib.item()
    logs["_mu"], logs["_std"], logs["_rpe"], logs["_vib"] = mu, std, rpe, vib
    return loss, logs, z, valid


def train_trajectory_encoder(
    agent: OrbitAgent,
    data: TrajectoryTensors,
    cfg: OrbitConfig,
    gen: torch.Generator,
    log: JsonlLogger,
    progress: bool = True,
    fused: bool | None = None,
) -> None:
    """Stage 1: e_phi and d_psi on RPE (+ NDA) + beta1 VIB, cosine learning rate.

    fused: run each step as one compiled call (interface/orbit/encoder_kernel.py: the same
    loss, gradients, Adam and random draws, so the same run for a seed up to float32 rounding)
    instead of torch autograd. None: fused where encoder_kernel.supports the configuration."""
    if fused is None:
        fused = encoder_kernel.supports(cfg, data)
    agent.train()
    fused_step = None
    if fused:
        fused_step = encoder_kernel.FusedEncoderStep(agent.traj_encoder, agent.decoder, data, cfg)
        lr_at = cosine(cfg.encoder_steps)

        def step_fn(step: int) -> dict:
            return fused_step(gen, cfg.lr * lr_at(step))  # LambdaLR's lr at this step
    else:
        params = list(agent.traj_encoder.parameters()) + list(agent.decoder.parameters())
        opt = torch.optim.Adam(params, lr=cfg.lr, fused=True)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, cosine(cfg.encoder_steps))
        if cfg.use_discriminator:
            d_opt = torch.optim.Adam(agent.discriminator.parameters(), lr=cfg.lr, fused=True)

        def step_fn(step: int) -> dict:
            batch = data.subset(data.sample_trajectories(cfg.encoder_batch, gen))
            loss, logs, z, valid = encoder_loss(agent, batch, cfg, gen, cfg.use_nda)
            for key in ("_mu", "_std", "_rpe", "_vib"):
                del logs[key]
            if cfg.use_discriminator:  # App. C: alternate 1 discriminator step, 1 encoder step
                succ = batch.success[:, None].expand_as(valid)[valid]
                d_loss = cfg.discriminator_weight * L.discriminator_loss(
                    agent.discriminator(z.detach()[valid]), succ
                )
                d_opt.zero_grad(set_to_none=True)
                d_loss.backward()
                d_opt.step()
                conf = L.encoder_confusion_loss(agent.discriminator(z[valid]), succ)
                loss = loss + cfg.discriminator_weight * conf
                logs.update(disc=d_loss.item(), confusion=conf.item())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            return {"loss": loss.detach(), **logs}

    try:
        with fused_step.blas_limit() if fused_step is not None else nullcontext():
            for step in tqdm(
                range(cfg.encoder_steps), desc="e_phi/d_psi", disable=not progress, mininterval=2
            ):
                logs = step_fn(step)
                if step % cfg.log_every == 0 or step == cfg.encoder_steps - 1:
                    log.log("encoder", step, **{k: float(v) for k, v in logs.items()})
    finally:
        if fused_step is not None:
            fused_step.close()


@torch.no_grad()
def embed_trajectories(
    agent: OrbitAgent, data: TrajectoryTensors, zero_rewards: bool = False, chunk: int = 256
) -> torch.Tensor:
    """Mean embedding e_phi(z_t | tau_{0:t}) at every step: (N, T, k) (eval mode, no dropout)."""
    was = agent.training
    agent.eval()
    out = []
    for i in range(0, data.n, chunk):
        sl = slice(i, i + chunk)
        r = torch.zeros_like(data.labels[sl]) if zero_rewards else data.labels[sl]
        mu, _, _ = agent.traj_encoder(data.states[sl], data.commands[sl], r)
        out.append(mu)
    agent.train(was)
    return torch.cat(out)


def full_embedding(per_step: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """e_phi(tau): the mean embedding after the last real step, (N, k)."""
    return per_step[torch.arange(len(lengths), device=lengths.device), (lengths - 1).clamp_min(0)]


class ValueConditioning:
    """What Q and V see besides s for step (b, t), and for s_{t+1}."""

    def __init__(self, kind: str, table: torch.Tensor, lengths: torch.Tensor):
        self.kind, self.table, self.lengths = kind, table, lengths

    def __call__(self, b: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.kind == "full":  # (N,k): one embedding per trajectory
            c = self.table[b]
            return c, c
        tn = torch.minimum(t + 1, self.lengths[b] - 1)  # per-step (N,T,.) table
        return self.table[b, t], self.table[b, tn]


def value_conditioning(
    agent: OrbitAgent, data: TrajectoryTensors, cfg: OrbitConfig
) -> ValueConditioning:
    values_on = variant_spec(cfg).values_on
    if values_on == "command":
        return ValueConditioning("per_step", data.commands, data.lengths)
    per_step = embed_trajectories(agent, data)
    if values_on == "prefix":
        return ValueConditioning("per_step", per_step, data.lengths)
    return ValueConditioning("full", full_embedding(per_step, data.lengths), data.lengths)


# ---------------------------------------------------------------- stage 2
def iql_losses(
    agent: OrbitAgent,
    data: TrajectoryTensors,
    b: torch.Tensor,
    t: torch.Tensor,
    c: torch.Tensor,
    cn: torch.Tensor,
    cfg: OrbitConfig,
) -> tuple[torch.Tensor, torch.Tensor]:
    """L_V (expectile of target Q) and L_Q (target r + gamma V(s')) on steps (b, t)."""
    s, a = data.states[b, t], data.actions[b, t]
    with torch.no_grad():
        q1t, q2t = agent.q_target(s, c.detach())
        q_tgt = torch.minimum(q1t, q2t).gather(1, a[:, None]).squeeze(1)
    # V(s) and V(s') in one forward (half the small ops); V(s') is a target, so detached
    v_both = agent.v(torch.cat([s, data.next_states[b, t]]), torch.cat([c, cn.detach()]))
    v_s, v_next = v_both[: len(b)], v_both[len(b) :].detach()
    lv = L.expectile_loss(q_tgt, v_s, cfg.expectile)
    q1, q2 = agent.q(s, c)
    lq = L.q_loss(
        q1.gather(1, a[:, None]).squeeze(1),
        q2.gather(1, a[:, None]).squeeze(1),
        data.value_rewards[b, t],
        v_next,
        data.terminals[b, t],
        cfg.gamma,
    )
    return lv, lq


def train_values(
    agent: OrbitAgent,
    data: TrajectoryTensors,
    cond: ValueConditioning,
    cfg: OrbitConfig,
    gen: torch.Generator,
    log: JsonlLogger,
    steps: int,
    progress: bool = True,
    start_step: int = 0,
    fused: bool | None = None,
) -> None:
    """Stage 2: `steps` IQL steps on Q and V (constant lr), Q' following Q by Polyak averaging.

    fused: run each step as one compiled call (interface/orbit/iql_kernel.py: the same losses,
    gradients and Adam, ~4x faster on the CPU) instead of torch autograd. None: fused on the
    CPU, torch elsewhere. The two draw their dropout masks from different generators, so they
    are not the same run for a seed."""
    if fused is None:
        fused = iql_kernel.supports(data)
    agent.train()
    if fused:  # its dropout seed is one draw from torch's global generator
        step_fn = iql_kernel.FusedValueStep(
            agent.q, agent.q_target, agent.v, data, cond.table, cond.kind != "full", cfg
        )
    else:
        # One Adam and one backward for both losses: L_V reaches only V's weights and L_Q only
        # Q's (each sees the other network through no_grad targets), and Adam is per-parameter,
        # so this is the same update as IQL's two optimisers with half the autograd calls.
        opt = torch.optim.Adam(
            [*agent.v.parameters(), *agent.q.parameters()], lr=cfg.lr, fused=True
        )

        def step_fn(b: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            c, cn = cond(b, t)
            lv, lq = iql_losses(agent, data, b, t, c, cn, cfg)
            opt.zero_grad(set_to_none=True)
            (lv + lq).backward()
            opt.step()
            soft_update(agent.q_target, agent.q, cfg.target_tau)
            return lv.detach(), lq.detach()

    for step in tqdm(range(steps), desc="IQL Q/V", disable=not progress, mininterval=2):
        b, t = data.sample_steps(cfg.batch_size, gen)
        lv, lq = step_fn(b, t)
        if step % cfg.log_every == 0 or step == steps - 1:
            log.log("values", start_step + step, loss_v=float(lv), loss_q=float(lq))


def train_encoder_end_to_end(
    agent: OrbitAgent,
    data: TrajectoryTensors,
    cfg: OrbitConfig,
    gen: torch.Generator,
    log: JsonlLogger,
    progress: bool = True,
) -> None:
    """Q8: e_phi trained on L_Q + L_V (+ beta1 VIB) instead of reward prediction."""
    enc_opt = torch.optim.Adam(agent.traj_encoder.parameters(), lr=cfg.lr, fused=True)
    sched = torch.optim.lr_scheduler.LambdaLR(enc_opt, cosine(cfg.encoder_steps))
    val_opt = torch.optim.Adam(
        list(agent.q.parameters()) + list(agent.v.parameters()), lr=cfg.lr, fused=True
    )
    agent.train()
    for step in tqdm(
        range(cfg.encoder_steps), desc="e_phi end-to-end", disable=not progress, mininterval=2
    ):
        batch = data.subset(data.sample_trajectories(cfg.encoder_batch, gen))
        mu, std, _ = agent.traj_encoder(
            batch.states, batch.commands, batch.labels, lengths=batch.lengths
        )
        valid = torch.arange(batch.t_max, device=mu.device)[None, :] < batch.lengths[:, None]
        z_tau = full_embedding(mu, batch.lengths)
        i = torch.randint(0, batch.n_steps, (cfg.batch_size,), generator=gen, device=gen.device)
        b, t = batch.flat_b[i], batch.flat_t[i]
        lv, lq = iql_losses(agent, batch, b, t, z_tau[b], z_tau[b], cfg)
        vib = L.vib_loss(mu, std, valid)
        loss = lv + lq + cfg.beta1 * vib
        enc_opt.zero_grad(set_to_none=True)
        val_opt.zero_grad(set_to_none=True)
        loss.backward()
        enc_opt.step()
        val_opt.step()
        sched.step()
        soft_update(agent.q_target, agent.q, cfg.target_tau)
        if step % cfg.log_every == 0 or step == cfg.encoder_steps - 1:
            log.log("encoder_e2e", step, loss_v=lv.item(), loss_q=lq.item(), vib=vib.item())


# ---------------------------------------------------------------- stage 3
@torch.no_grad()
def advantage_weights(
    agent: OrbitAgent,
    data: TrajectoryTensors,
    cond: ValueConditioning | None,
    cfg: OrbitConfig,
    chunk: int = 8192,
) -> torch.Tensor:
    """AWR weights min(exp(A / beta2), clip) for every real step: (M,) aligned with
    data.flat_b/flat_t.

    BC baselines (cond None) weight every step 1.
    """
    if cond is None:
        return torch.ones(data.n_steps, device=data.lengths.device)
    was = agent.training
    agent.eval()
    out = []
    for i in range(0, data.n_steps, chunk):
        b, t = data.flat_b[i : i + chunk], data.flat_t[i : i + chunk]
        c, _ = cond(b, t)
        s, a = data.states[b, t], data.actions[b, t]
        q1, q2 = agent.q_target(s, c)
        adv = torch.minimum(q1, q2).gather(1, a[:, None]).squeeze(1) - agent.v(s, c)
        out.append(L.awr_weights(adv, cfg.beta2, cfg.awr_clip, cfg.beta2_convention))
    agent.train(was)
    return torch.cat(out)


@torch.no_grad()
def history_embeddings(
    agent: OrbitAgent, data: TrajectoryTensors, cfg: OrbitConfig, chunk: int = 4096
) -> torch.Tensor:
    """e_eta mean for every real step, (M, k). Factors are per-step, so compute them once per
    step and combine over windows by gathering (W times cheaper than re-running the MLP)."""
    was = agent.training
    agent.eval()
    mu, std = agent.hist_encoder.factors(data.states, data.commands)  # (N,T,k)
    out = []
    W = cfg.history_window
    offs = torch.arange(-W + 1, 1, device=mu.device)
    for i in range(0, data.n_steps, chunk):
        b, t = data.flat_b[i : i + chunk], data.flat_t[i : i + chunk]
        idx = t[:, None] + offs[None, :]
        mask = idx >= 0
        idx = idx.clamp_min(0)
        bb = b[:, None].expand_as(idx)
        m, _ = agent.hist_encoder.combine(mu[bb, idx], std[bb, idx], mask)
        out.append(m)
    agent.train(was)
    return torch.cat(out)


def policy_step_loss(
    agent: OrbitAgent,
    data: TrajectoryTensors,
    b: torch.Tensor,
    t: torch.Tensor,
    weights: torch.Tensor,
    cfg: OrbitConfig,
    cached_cond: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict]:
    """AWR loss (+ beta3 VIB on e_eta) on steps (b, t); cached_cond skips the history encoder."""
    s, a = data.states[b, t], data.actions[b, t]
    logs = {}
    if cached_cond is not None:
        cond, vib = cached_cond, s.new_zeros(())
    elif variant_spec(cfg).acts_on == "command":
        cond, vib = data.commands[b, t], s.new_zeros(())
    else:
        ws, wx, mask = data.windows(b, t, cfg.history_window)
        cond, std = agent.hist_encoder(ws, wx, mask)
        vib = L.gaussian_kl_standard(cond, std).mean()
        logs["vib_eta"] = vib.item()
    bc = L.awr_loss(agent.policy(s, cond), a, weights)
    logs["awr"] = bc.item()
    return bc + cfg.beta3 * vib, logs


def history_posteriors_prefix(
    agent: OrbitAgent, data: TrajectoryTensors, traj: torch.Tensor, window: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """e_eta's posterior at every step of trajectories `traj`: (n, T, k) mean and std.

    The product of Gaussians over [t-W+1, t] is a sum of precisions and precision-weighted
    means, so each window is a difference of two prefix sums (same numbers as combine())."""
    T = int(data.lengths[traj].max())
    mu, std = agent.hist_encoder.factors(data.states[traj, :T], data.commands[traj, :T])
    steps = torch.arange(T, device=mu.device)
    valid = (steps[None, :] < data.lengths[traj][:, None]).unsqueeze(-1).to(mu.dtype)
    prec = valid / std.pow(2)
    cp, cpm = prec.cumsum(1), (prec * mu).cumsum(1)
    if window < T:
        cp = cp - torch.nn.functional.pad(cp, (0, 0, window, 0))[:, :T]
        cpm = cpm - torch.nn.functional.pad(cpm, (0, 0, window, 0))[:, :T]
    total = cp.clamp_min(1e-8)
    return cpm / total, total.rsqrt()


def prefix_policy_loss(
    agent: OrbitAgent,
    data: TrajectoryTensors,
    traj: torch.Tensor,
    row: torch.Tensor,
    t: torch.Tensor,
    weights: torch.Tensor,
    cfg: OrbitConfig,
) -> tuple[torch.Tensor, dict]:
    """policy_step_loss for steps drawn by sample_steps_by_trajectory: e_eta's factors once per
    trajectory, every window from prefix sums (W times fewer factor evaluations). weights (M,)
    over data's real steps."""
    mu, std = history_posteriors_prefix(agent, data, traj, cfg.history_window)
    b = traj[row]
    cond = mu[row, t]
    vib = L.gaussian_kl_standard(cond, std[row, t]).mean()
    bc = L.awr_loss(
        agent.policy(data.states[b, t], cond), data.actions[b, t], weights[data.flat_index[b, t]]
    )
    return bc + cfg.beta3 * vib, {"awr": bc.item(), "vib_eta": vib.item()}


def sample_steps_by_trajectory(
    data: TrajectoryTensors,
    n_traj: int,
    n_steps: int,
    gen: torch.Generator,
    among: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """n_traj trajectories (prob. proportional to length), n_steps // n_traj steps uniformly in
    each: every real step is equally likely. among: draw only from these trajectory indices
    (fine-tuning's offline and online halves). Returns traj (n_traj,), row (S,) into traj,
    t (S,)."""
    if among is None:
        traj = torch.multinomial(data.lengths.float(), n_traj, replacement=True, generator=gen)
    else:
        pick = torch.multinomial(
            data.lengths[among].float(), n_traj, replacement=True, generator=gen
        )
        traj = among[pick]
    per = max(1, n_steps // n_traj)
    t = (
        torch.rand(n_traj, per, generator=gen, device=gen.device) * data.lengths[traj][:, None]
    ).long()
    row = torch.arange(n_traj, device=gen.device)[:, None].expand(-1, per)
    return traj, row.reshape(-1), t.reshape(-1)


def train_policy(
    agent: OrbitAgent,
    data: TrajectoryTensors,
    weights: torch.Tensor,
    cfg: OrbitConfig,
    gen: torch.Generator,
    log: JsonlLogger,
    progress: bool = True,
    zero_reward_cond: torch.Tensor | None = None,
    fused: bool | None = None,
) -> None:
    """pi (and e_eta for its first `encoder_steps` steps) on advantage-weighted BC.

    `weights` is (M,) over data's real steps. zero_reward_cond (M,k): Q6's frozen e_phi
    embeddings of the history with rewards zeroed, instead of e_eta.
    fused: run each step as one compiled call (interface/orbit/iql_kernel.py: the same loss,
    gradients and Adam), for the joint pi + e_eta steps on per-step windows and for pi alone on
    a frozen cache; None: on the CPU. Its dropout masks come from another generator, so the two
    paths are not the same run.
    """
    use_hist = uses_history_encoder(cfg)
    groups = [{"params": list(agent.policy.parameters())}]
    lambdas = [cosine(cfg.policy_steps)]
    joint = cfg.encoder_steps if cfg.history_encoder_steps is None else cfg.history_encoder_steps
    hist_steps = min(joint, cfg.policy_steps) if use_hist else 0
    if use_hist:
        groups.append({"params": list(agent.hist_encoder.parameters())})
        lambdas.append(cosine(hist_steps))
    opt = torch.optim.Adam(groups, lr=cfg.lr, fused=True)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambdas)
    cache = zero_reward_cond
    if fused is None:
        fused = iql_kernel.supports(data)
    fused_step = fused_joint = None
    agent.train()
    for step in tqdm(range(cfg.policy_steps), desc="pi/e_eta", disable=not progress, mininterval=2):
        if use_hist and step == hist_steps:  # e_eta is done: freeze it and cache its embeddings
            agent.hist_encoder.requires_grad_(False)
            cache = history_embeddings(agent, data, cfg)
        if fused and cache is not None and fused_step is None:
            fused_step = iql_kernel.FusedPolicyStep(
                agent.policy, data, cache, weights, cfg, optimizer=opt
            )  # Adam's moments carry on from the joint phase
        if fused_step is not None:  # pi alone on a frozen cache: one compiled call a step
            i = torch.randint(0, data.n_steps, (cfg.batch_size,), generator=gen, device=gen.device)
            loss = fused_step(i, cfg.lr * lambdas[0](step))  # LambdaLR's lr at this step
            if step % cfg.log_every == 0 or step == cfg.policy_steps - 1:
                log.log("policy", step, loss=loss, awr=loss)
            continue
        if fused and cache is None and use_hist and cfg.policy_batch_trajectories == 0:
            if fused_joint is None:  # pi + e_eta on every step's window: one compiled call
                fused_joint = iql_kernel.FusedJointStep(
                    agent.policy, agent.hist_encoder, data, weights, cfg, optimizer=opt
                )
            i = torch.randint(0, data.n_steps, (cfg.batch_size,), generator=gen, device=gen.device)
            loss, awr, vib = fused_joint(i, cfg.lr * lambdas[0](step), cfg.lr * lambdas[1](step))
            if step % cfg.log_every == 0 or step == cfg.policy_steps - 1:
                log.log("policy", step, loss=loss, vib_eta=vib, awr=awr)
            continue
        if cache is None and use_hist and cfg.policy_batch_trajectories > 0:
            traj, row, t = sample_steps_by_trajectory(
                data, cfg.policy_batch_trajectories, cfg.batch_size, gen
            )
            loss, logs = prefix_policy_loss(agent, data, traj, row, t, weights, cfg)
        else:
            i = torch.randint(0, data.n_steps, (cfg.batch_size,), generator=gen, device=gen.device)
            b, t = data.flat_b[i], data.flat_t[i]
            loss, logs = policy_step_loss(
                agent, data, b, t, weights[i], cfg, None if cache is None else cache[i]
            )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % cfg.log_every == 0 or step == cfg.policy_steps - 1:
            log.log("policy", step, loss=loss.item(), **logs)
    if use_hist:
        agent.hist_encoder.requires_grad_(True)


# ---------------------------------------------------------------- the whole thing
def pretrain(
    dataset: TrajectoryDataset,
    config: OrbitConfig,
    seed: int = 0,
    log_path: str | Path | None = None,
    progress: bool = True,
    encoder_from: OrbitAgent | None = None,
    device: str = "cpu",
) -> OrbitAgent:
    """Alg. 1 lines 1-3 for `config.variant`. Returns the trained agent (eval mode, on the CPU).

    encoder_from: reuse that agent's trained e_phi and d_psi and skip stage 1 (Q6 and Q7 change
    only stages 2-3, so the ablation trains ORBIT's encoder once per seed and shares it).
    device: where to train: "cpu", "cuda" or "auto" (cuda when torch sees one). The weights
    start from the same CPU initialisation either way; the sampling streams are per device, so
    a CUDA run is not the CPU run's numbers (and e_phi's GRU is nn.GRU's there, not the
    compiled CPU loops)."""
    cfg = config
    spec = variant_spec(cfg)
    if not spec.offline_stage:
        raise ValueError(
            f"variant {cfg.variant} has no offline stage: use orbit.finetune.online_from_scratch"
        )
    if dataset.domain != cfg.domain:
        raise ValueError(f"dataset is for domain {dataset.domain!r}, config for {cfg.domain!r}")
    dev = torch.device(resolve_device(device))
    torch.manual_seed(seed)
    gen = torch.Generator(device=dev).manual_seed(seed)
    log = JsonlLogger(log_path)
    if spec.successes_only:
        keep = [i for i in range(dataset.n_episodes) if dataset.success[i]]
        if not keep:
            raise ValueError("filtered BC needs at least one successful episode")
        dataset = dataset.subset(keep)
    data = TrajectoryTensors.from_dataset(dataset, cfg).to(dev)
    agent = OrbitAgent(cfg).to(dev)  # initialised on the CPU (same weights), then moved
    t0 = time.time()

    if not spec.has_values:  # behaviour cloning: every step weighted alike
        weights = advantage_weights(agent, data, None, cfg)
        train_policy(agent, data, weights, cfg, gen, log, progress)
    else:
        if spec.end_to_end_encoder:
            train_encoder_end_to_end(agent, data, cfg, gen, log, progress)
        elif encoder_from is not None:
            agent.traj_encoder.load_state_dict(encoder_from.traj_encoder.state_dict())
            agent.decoder.load_state_dict(encoder_from.decoder.state_dict())
            log.log("encoder_reused", 0)
        elif spec.trajectory_encoder:
            train_trajectory_encoder(agent, data, cfg, gen, log, progress)
        cond = value_conditioning(agent, data, cfg)
        remaining = cfg.value_steps - (cfg.encoder_steps if spec.end_to_end_encoder else 0)
        train_values(agent, data, cond, cfg, gen, log, max(remaining, 0), progress)
        weights = advantage_weights(agent, data, cond, cfg)
        zero_r = None
        if spec.acts_on == "trajectory_gru":  # Q6: pi sees e_phi of the history, rewards zeroed
            per_step = embed_trajectories(agent, data, zero_rewards=True)
            zero_r = per_step[data.flat_b, data.flat_t]
        train_policy(agent, data, weights, cfg, gen, log, progress, zero_reward_cond=zero_r)
    agent.meta = {
        "seed": seed,
        "n_episodes": dataset.n_episodes,
        "n_steps": dataset.n_steps,
        "train_time_s": round(time.time() - t0, 1),
        "dataset_success_rate": float(dataset.success.mean()),
        "device": str(dev),
    }
    log.log("done", 0, train_time_s=time.time() - t0)
    return agent.to("cpu").eval()
