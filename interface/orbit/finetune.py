"""Online fine-tuning, Alg. 1 lines 4-17, as an object the live server drives between episodes.

    ft = FineTuner(agent, offline_dataset)        # copies the agent; lines 4-5
    losses = ft.update(episode)                   # lines 7-17 (n + m gradient steps)
    interface.load_policy_state_dict(ft.policy_state_dict())   # atomic swap

`update` may run on a worker thread: it only touches the FineTuner's own copy of the
networks (under its own lock) and publishes a fresh policy state dict when it is done,
so the interface that is acting never sees half-updated weights.

Choices the paper leaves open (documented here):
* Value steps reuse the trajectories of the encoder mini-batch (8 offline + 8 online), with
  z_tau from the encoder just updated (detached), and draw half the 256 transitions from
  each side; that keeps the 50/50 mix without a second GRU pass per step.
* For the m policy steps the embeddings of a pool of `finetune_pool` offline trajectories
  and the `finetune_pool` most recent online ones are refreshed once per update.
* Learning rates are constant (user-study appendix: "a constant learning rate of 3e-4").
* The trust region's targets e_phi_bar(tau) are computed once per offline trajectory and cached
  (the frozen encoder and the offline data never change, so these are the numbers a GRU pass per
  step would give, without that pass).
* With `policy_batch_trajectories` > 0 (lander, pushing) the m policy steps draw their 256 steps
  as pretraining does: that many trajectories, half offline and half online (each with
  probability proportional to its length), an equal share of uniform steps in each, and e_eta's
  windows from prefix sums. Still uniform over steps within each half; 200x fewer factor
  evaluations for the lander's 200-step window.
"""

from __future__ import annotations

import copy
import dataclasses
import threading
import time
from collections.abc import Callable

import torch

from interface.dataset import Episode, TrajectoryDataset
from interface.orbit import losses as L
from interface.orbit.agent import OrbitAgent, uses_history_encoder, uses_trajectory_encoder
from interface.orbit.config import OrbitConfig
from interface.orbit.data import TrajectoryTensors, merge
from interface.orbit.guard import GuardConfig, GuardEvent, PolicyGuard
from interface.orbit.pretrain import (
    ValueConditioning,
    advantage_weights,
    encoder_loss,
    full_embedding,
    iql_losses,
    policy_step_loss,
    prefix_policy_loss,
    sample_steps_by_trajectory,
    soft_update,
)


def half_and_half(
    n: int, n_offline: int, n_online: int, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices for a mini-batch of n: n//2 offline and n - n//2 online (with replacement).

    Without offline data (Q10) the whole batch is online."""
    if n_offline == 0:
        return torch.zeros(0, dtype=torch.int64), torch.randint(0, n_online, (n,), generator=gen)
    k = n // 2
    return (
        torch.randint(0, n_offline, (k,), generator=gen),
        torch.randint(0, n_online, (n - k,), generator=gen),
    )


class FineTuner:
    """Alg. 1's online loop for one user. Thread-safe; `update` serialises on a lock."""

    def __init__(
        self,
        agent: OrbitAgent,
        offline_dataset: TrajectoryDataset | None,
        config: OrbitConfig | None = None,
        seed: int = 0,
        guard: GuardConfig | None = None,
    ):
        """guard: keep the best policy and swap back on a collapse (interface/orbit/guard.py);
        None fine-tunes unguarded, as Alg. 1."""
        cfg = config or agent.cfg
        if not (uses_trajectory_encoder(cfg) and uses_history_encoder(cfg)):
            raise ValueError(
                f"fine-tuning is defined for ORBIT variants with both encoders, not {cfg.variant!r}"
            )
        scratch = cfg.online_from_scratch
        # Fine-tuning removes NDA (Sec. II-C); Q10 keeps it (App. B).
        self.cfg = dataclasses.replace(cfg, use_nda=scratch and cfg.use_nda)
        self.agent = copy.deepcopy(agent).train()
        self.frozen_encoder = copy.deepcopy(agent.traj_encoder).eval().requires_grad_(False)
        if not scratch:
            self.agent.decoder.requires_grad_(False)  # frozen decoder d_psi
        self.offline = (
            TrajectoryTensors.from_dataset(offline_dataset, self.cfg)
            if offline_dataset is not None
            else None
        )
        if self.offline is None and not scratch:
            raise ValueError("fine-tuning needs the offline dataset (50/50 batches, trust region)")
        self.online_episodes: list[Episode] = []
        self.online: TrajectoryTensors | None = None
        self.t_max = self.offline.t_max if self.offline is not None else 200
        self.gen = torch.Generator().manual_seed(seed)
        a = self.agent
        enc_params = list(a.traj_encoder.parameters()) + (
            list(a.decoder.parameters()) if scratch else []
        )
        self.enc_opt = torch.optim.Adam(enc_params, lr=self.cfg.finetune_lr)
        self.v_opt = torch.optim.Adam(a.v.parameters(), lr=self.cfg.finetune_lr)
        self.q_opt = torch.optim.Adam(a.q.parameters(), lr=self.cfg.finetune_lr)
        self.pi_opt = torch.optim.Adam(
            list(a.policy.parameters()) + list(a.hist_encoder.parameters()), lr=self.cfg.finetune_lr
        )
        self._lock = threading.Lock()
        self._policy_sd = a.policy_state_dict()
        self.n_updates = 0
        self.encoder_probe: Callable[[dict, torch.Tensor, dict], None] | None = None
        """Called before every encoder step's backward with its terms, total loss and
        `last_posterior` (scripts/diagnose_trust_region.py measures per-term gradients through
        it); None in normal use."""
        self.guard = PolicyGuard(guard) if guard is not None else None
        self.last_guard_event: GuardEvent | None = None
        """The guard's swap back or freeze at the last update (None: none happened)."""
        self.last_posterior: dict[str, torch.Tensor | int] = {}
        """The last encoder step's mu, std, valid, k (and mu_bar, std_bar with a trust region)."""
        self._frozen_cache: dict[str, torch.Tensor] = {}  # e_phi_bar on offline trajectories

    @property
    def n_offline(self) -> int:
        return self.offline.n if self.offline is not None else 0

    def policy_state_dict(self) -> dict[str, torch.Tensor]:
        """The latest published acting weights (a private copy; safe to load anywhere)."""
        return {k: v.clone() for k, v in self._policy_sd.items()}

    def update(
        self, episode: Episode, n_steps: int | None = None, m_steps: int | None = None
    ) -> dict:
        """Add one finished episode and take n encoder/value steps and m policy steps."""
        if episode.length == 0:
            raise ValueError("cannot fine-tune on an empty episode")
        if (
            episode.states.shape[1] != self.cfg.state_dim
            or episode.commands.shape[1] != self.cfg.command_dim
        ):
            raise ValueError("episode dimensions do not match the agent")
        with self._lock:
            t0 = time.perf_counter()
            self.online_episodes.append(episode)
            # online episodes may be longer than every offline one (offline t_max < max_steps)
            new = TrajectoryTensors.from_episodes(
                [episode], self.cfg, t_max=max(self.t_max, episode.length)
            )
            self.online = new if self.online is None else merge(self.online, new)
            n = n_steps if n_steps is not None else self.cfg.finetune_n
            m = m_steps if m_steps is not None else self.cfg.finetune_m
            event = None
            if self.guard is not None and (n or m):  # (n = m = 0 only rebuilds a buffer)
                event = self.guard.observe(bool(episode.success), self)
                if self.guard.skips_steps(event):
                    # act with the champion exactly (while the start's record is played, the
                    # pretrained weights); no step from its state now
                    n = m = 0
            logs = self._steps(n, m)
            self._policy_sd = self.agent.policy_state_dict()
            self.n_updates += 1
            logs["update_s"] = time.perf_counter() - t0
            logs["n_online"] = len(self.online_episodes)
            if self.guard is not None:
                logs["guard_swaps"] = float(self.guard.swaps)
                logs["guard_frozen"] = float(self.guard.frozen)
            self.last_guard_event = event
            return logs

    def snapshot(self) -> dict:
        """The whole fine-tuning state (every network, the optimisers' moments, the sampling
        generator), deep-copied: what the guard keeps of its champion."""
        return {
            "agent": {k: v.detach().clone() for k, v in self.agent.state_dict().items()},
            "optimizers": [copy.deepcopy(o.state_dict()) for o in self._optimizers()],
        }

    def restore(self, snap: dict) -> None:
        """Put a `snapshot` back (the online buffer is kept) and publish its policy."""
        self.agent.load_state_dict(snap["agent"])
        for opt, sd in zip(self._optimizers(), snap["optimizers"], strict=True):
            opt.load_state_dict(copy.deepcopy(sd))
        self._policy_sd = self.agent.policy_state_dict()

    def _optimizers(self) -> list[torch.optim.Optimizer]:
        return [self.enc_opt, self.v_opt, self.q_opt, self.pi_opt]

    # ------------------------------------------------------------------
    def _batch(self, n: int) -> tuple[TrajectoryTensors, torch.Tensor]:
        """A mini-batch of trajectories: first the offline ones (indices `off` into the offline
        data), then the online ones."""
        off, on = half_and_half(n, self.n_offline, self.online.n, self.gen)
        parts = []
        if len(off):
            parts.append(self.offline.subset(off))
        parts.append(self.online.subset(on))
        batch = parts[0] if len(parts) == 1 else merge(*parts)
        return batch, off

    def _frozen_posteriors(self, off: torch.Tensor, T: int) -> tuple[torch.Tensor, torch.Tensor]:
        """e_phi_bar's posterior (mean, std) on offline trajectories `off`, (len(off), T, k).

        Each offline trajectory is encoded by the frozen encoder (eval mode: no dropout) the
        first time a batch draws it and cached; steps past its length are mean 0, std 1 (the
        trust region masks them out)."""
        c = self._frozen_cache
        if not c:
            shape = (self.offline.n, self.offline.t_max, self.cfg.latent_dim)
            c["mu"], c["std"] = torch.zeros(shape), torch.ones(shape)
            c["done"] = torch.zeros(self.offline.n, dtype=torch.bool)
        todo = off[~c["done"][off]].unique()
        if len(todo):
            sub = self.offline.subset(todo)
            with torch.no_grad():
                mu, std, _ = self.frozen_encoder(
                    sub.states, sub.commands, sub.labels, lengths=sub.lengths
                )
            c["mu"][todo, : sub.t_max], c["std"][todo, : sub.t_max] = mu, std
            c["done"][todo] = True
        mu, std = c["mu"][off], c["std"][off]
        if T <= mu.shape[1]:
            return mu[:, :T], std[:, :T]
        pad = (0, 0, 0, T - mu.shape[1])
        return torch.nn.functional.pad(mu, pad), torch.nn.functional.pad(std, pad, value=1.0)

    def _steps(self, n: int, m: int) -> dict:
        cfg, a, gen = self.cfg, self.agent, self.gen
        logs: dict[str, float] = {}
        a.train()
        # ---- lines 8-12: n steps on e_phi (RPE + VIB + TR) and IQL
        for _ in range(n):
            batch, off = self._batch(cfg.encoder_batch)
            terms, enc_logs, mu, valid = self.encoder_terms(batch, off)
            loss = terms["rpe"] + cfg.beta1 * terms["vib"]
            if "trust_region" in terms:
                loss = loss + cfg.beta4 * terms["trust_region"]
            if self.encoder_probe is not None:
                self.encoder_probe(terms, loss, self.last_posterior)
            self.enc_opt.zero_grad(set_to_none=True)
            loss.backward()
            self.enc_opt.step()
            logs.update(enc_logs, encoder_loss=loss.item())

            # IQL on z_tau of the same trajectories (this step's forward pass, detached: one
            # encoder update stale, which saves a second GRU pass per step)
            z_tau = full_embedding(mu.detach(), batch.lengths)
            b, t = self._transitions(batch, len(off), cfg.batch_size)
            lv, lq = iql_losses(a, batch, b, t, z_tau[b], z_tau[b], cfg)
            self.v_opt.zero_grad(set_to_none=True)
            lv.backward()
            self.v_opt.step()
            self.q_opt.zero_grad(set_to_none=True)
            lq.backward()
            self.q_opt.step()
            soft_update(a.q_target, a.q, cfg.target_tau)
            logs.update(loss_v=lv.item(), loss_q=lq.item())

        # ---- lines 13-16: m steps on pi and e_eta
        if m > 0:
            pool, k = self._policy_pool()
            with torch.no_grad():
                was = a.training
                a.eval()
                mu, _, _ = a.traj_encoder(
                    pool.states, pool.commands, pool.labels, lengths=pool.lengths
                )
                a.train(was)
            cond = ValueConditioning("full", full_embedding(mu, pool.lengths), pool.lengths)
            weights = advantage_weights(a, pool, cond, cfg)  # (M,) over pool's real steps
            offline_steps = pool.flat_b < k
            idx_off = offline_steps.nonzero().squeeze(1)
            idx_on = (~offline_steps).nonzero().squeeze(1)
            for _ in range(m):
                if cfg.policy_batch_trajectories > 0:
                    loss, pol_logs = self._policy_loss_by_trajectory(pool, k, weights)
                else:
                    half = cfg.batch_size // 2 if len(idx_off) else 0
                    n_on = cfg.batch_size - half
                    sel = [idx_on[torch.randint(0, len(idx_on), (n_on,), generator=gen)]]
                    if half:
                        sel.append(idx_off[torch.randint(0, len(idx_off), (half,), generator=gen)])
                    i = torch.cat(sel)
                    loss, pol_logs = policy_step_loss(
                        a, pool, pool.flat_b[i], pool.flat_t[i], weights[i], cfg
                    )
                self.pi_opt.zero_grad(set_to_none=True)
                loss.backward()
                self.pi_opt.step()
                logs.update(pol_logs, policy_loss=loss.item())
            logs["mean_weight"] = weights.mean().item()
        a.eval()
        return logs

    def encoder_terms(
        self, batch: TrajectoryTensors, off: torch.Tensor
    ) -> tuple[dict[str, torch.Tensor], dict[str, float], torch.Tensor, torch.Tensor]:
        """The unweighted terms of Alg. 1 line 10 on one mini-batch whose first len(off)
        trajectories are the offline ones `off` (indices into the offline data, as `_batch`
        returns them): "rpe" (the Appendix-B weighted means), "vib" (beta1's term) and, when
        beta4 > 0 and the batch has offline trajectories, "trust_region" (Eqn. 7 on those,
        against the frozen pretrained e_phi_bar, whose posteriors are cached). Returns the
        terms, their float logs, e_phi's mean mu (B,T,k) and the valid-step mask."""
        cfg, k = self.cfg, len(off)
        use_nda = cfg.use_nda and batch.n >= 2
        loss, logs, _, valid = encoder_loss(self.agent, batch, cfg, self.gen, use_nda)
        mu, std = logs.pop("_mu"), logs.pop("_std")
        terms = {"rpe": logs.pop("_rpe"), "vib": logs.pop("_vib")}
        if cfg.beta4 > 0 and k > 0:  # trust region on the offline half of the batch
            mu_bar, std_bar = self._frozen_posteriors(off, batch.t_max)
            tr = L.trust_region_loss(
                mu_bar, std_bar, mu[:k], std[:k], valid[:k], cfg.trust_region_form
            )
            terms["trust_region"] = tr
            logs["trust_region"] = tr.item()
            self.last_posterior = dict(mu_bar=mu_bar, std_bar=std_bar)
        else:
            self.last_posterior = {}
        self.last_posterior.update(mu=mu, std=std, valid=valid, k=k)
        return terms, logs, mu, valid

    def _policy_loss_by_trajectory(
        self, pool: TrajectoryTensors, k: int, weights: torch.Tensor
    ) -> tuple[torch.Tensor, dict]:
        """One policy step's loss on `policy_batch_trajectories` trajectories of the pool (half
        from its first k, offline, half from the rest; all online when k = 0)."""
        cfg, n_traj, n_steps = self.cfg, self.cfg.policy_batch_trajectories, self.cfg.batch_size
        halves = [(torch.arange(k, pool.n), n_traj - n_traj // 2, n_steps - n_steps // 2)]
        if k:
            halves.append((torch.arange(k), n_traj // 2, n_steps // 2))
        trajs, rows, ts = [], [], []
        for among, nt, ns in halves:
            traj, row, t = sample_steps_by_trajectory(pool, nt, ns, self.gen, among=among)
            rows.append(row + sum(len(x) for x in trajs))
            trajs.append(traj)
            ts.append(t)
        traj, row, t = torch.cat(trajs), torch.cat(rows), torch.cat(ts)
        return prefix_policy_loss(self.agent, pool, traj, row, t, weights, cfg)

    def _transitions(
        self, batch: TrajectoryTensors, k: int, n: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """n steps from batch: half from its first k (offline) trajectories, half from the rest."""
        is_off = batch.flat_b < k
        idx_off, idx_on = is_off.nonzero().squeeze(1), (~is_off).nonzero().squeeze(1)
        half = n // 2 if len(idx_off) else 0
        sel = [idx_on[torch.randint(0, len(idx_on), (n - half,), generator=self.gen)]]
        if half:
            sel.append(idx_off[torch.randint(0, len(idx_off), (half,), generator=self.gen)])
        i = torch.cat(sel)
        return batch.flat_b[i], batch.flat_t[i]

    def _policy_pool(self) -> tuple[TrajectoryTensors, int]:
        P = self.cfg.finetune_pool
        on = torch.arange(max(0, self.online.n - P), self.online.n)
        parts, k = [], 0
        if self.n_offline:
            off = torch.randint(0, self.n_offline, (P,), generator=self.gen)
            parts.append(self.offline.subset(off))
            k = P
        parts.append(self.online.subset(on))
        return (parts[0] if len(parts) == 1 else merge(*parts)), k
