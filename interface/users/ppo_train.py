"""Training the PPO simulated user (paper appendix) with Stable-Baselines3.

    orbit user train --domain nav --timesteps 3000000 --seed 0 --out runs/ppo_nav

The intent tasks are SB3 `VecEnv`s that step all their environments in one call (navigation
is vectorised with numpy; Lunar Lander loops over Box2D worlds). See interface/users/ppo.py
for the task definitions and the choices the paper leaves open.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from interface.users.ppo import PAPER_PPO, PPOPolicy, lander_observation, nav_observation


class IntentVecEnv(VecEnv):
    """Base: n episodes of an intent task, auto-reset, SB3's VecEnv contract."""

    max_steps = 200

    def __init__(
        self, n: int, observation_space: spaces.Space, action_space: spaces.Space, seed: int
    ) -> None:
        super().__init__(n, observation_space, action_space)
        self.rng = np.random.default_rng(seed)
        self.steps = np.zeros(n, np.int64)
        self.episode_returns = np.zeros(n)
        self._actions: np.ndarray | None = None

    # -- task hooks
    def _reset_envs(self, idx: np.ndarray) -> None:
        raise NotImplementedError

    def _obs(self) -> np.ndarray:
        raise NotImplementedError

    def _step_envs(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> reward (n,), terminated (n,), success (n,)."""
        raise NotImplementedError

    # -- VecEnv
    def reset(self) -> np.ndarray:
        self._reset_envs(np.arange(self.num_envs))
        self.steps[:] = 0
        self.episode_returns[:] = 0
        return self._obs().astype(np.float32)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        reward, terminated, success = self._step_envs(self._actions)
        self.steps += 1
        self.episode_returns += reward
        truncated = (self.steps >= self.max_steps) & ~terminated
        done = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        obs = self._obs().astype(np.float32)
        idx = np.flatnonzero(done)
        for i in idx:
            infos[i]["terminal_observation"] = obs[i].copy()
            infos[i]["TimeLimit.truncated"] = bool(truncated[i])
            infos[i]["episode"] = {"r": float(self.episode_returns[i]), "l": int(self.steps[i])}
            infos[i]["is_success"] = bool(success[i])
        if len(idx):
            self._reset_envs(idx)
            self.steps[idx] = 0
            self.episode_returns[idx] = 0
            obs = self._obs().astype(np.float32)
        return obs, reward.astype(np.float32), done, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *args, indices=None, **kwargs) -> list[Any]:
        return [getattr(self, method_name)(*args, **kwargs)] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class: type, indices=None) -> list[bool]:
        return [False] * len(self._get_indices(indices))

    def seed(self, seed: int | None = None) -> list[int | None]:
        self.rng = np.random.default_rng(seed)
        return [seed] * self.num_envs


def geodesic_distance(positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """(n,) length of the shortest path through the door centres to each goal (rooms are convex,
    so straight segments between a point, door centres and the goal stay in free space)."""
    from interface.domains.navigation import DOOR_CENTRES, GOALS, room_of

    p = np.asarray(positions, np.float64).reshape(-1, 2)
    g = GOALS[np.asarray(goals, np.int64)]
    r = room_of(p)
    diff = (np.asarray(goals) - r) % 4

    def via(*doors: np.ndarray) -> np.ndarray:
        pts = [p, *doors, g]
        return sum(np.linalg.norm(b - a, axis=1) for a, b in zip(pts[:-1], pts[1:], strict=True))

    d = DOOR_CENTRES
    out = np.linalg.norm(g - p, axis=1)
    out = np.where(diff == 1, via(d[r]), out)
    out = np.where(diff == 3, via(d[(r - 1) % 4]), out)
    opposite = np.minimum(via(d[r], d[(r + 1) % 4]), via(d[(r - 1) % 4], d[(r - 2) % 4]))
    return np.where(diff == 2, opposite, out)


class NavIntentVecEnv(IntentVecEnv):
    """Four rooms; obs (x, y, one-hot goal); action a 2-D velocity.

    Reward: 1 on success, plus potential-based shaping gamma * phi(s') - phi(s) with phi = minus
    the geodesic distance to the goal through the doors (phi = 0 at the goal). The paper does not
    give its PPO user's reward; with the success reward alone PPO stalled at 70 % (it went
    straight at the goal and stuck on walls: results/users/README.md). Potential-based shaping
    leaves the optimal policy unchanged (Ng, Harada, Russell 1999)."""

    gamma = 0.99  # SB3's default discount, which the shaping must use

    def __init__(self, n: int, seed: int = 0) -> None:
        from interface.domains.navigation import MAX_STEPS

        obs_space = spaces.Box(-1.0, 1.0, (6,), np.float32)
        act_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        super().__init__(n, obs_space, act_space, seed)
        self.max_steps = MAX_STEPS
        self.pos = np.zeros((n, 2))
        self.goals = np.zeros(n, np.int64)

    def _reset_envs(self, idx: np.ndarray) -> None:
        from interface.domains.navigation import GOALS, SUCCESS_RADIUS, sample_free_positions

        g = self.rng.integers(0, 4, len(idx))
        self.goals[idx] = g
        self.pos[idx] = sample_free_positions(self.rng, len(idx), GOALS[g], SUCCESS_RADIUS)

    def _obs(self) -> np.ndarray:
        return nav_observation(self.pos, self.goals)

    def _step_envs(self, actions: np.ndarray):
        from interface.domains.navigation import GOALS, STEP_LENGTH, SUCCESS_RADIUS, move

        a = np.clip(np.asarray(actions, np.float64).reshape(-1, 2), -1.0, 1.0)
        d = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1.0)
        before = -geodesic_distance(self.pos, self.goals)
        self.pos = move(self.pos, d, STEP_LENGTH)
        success = np.linalg.norm(self.pos - GOALS[self.goals], axis=1) <= SUCCESS_RADIUS
        after = np.where(success, 0.0, -geodesic_distance(self.pos, self.goals))
        reward = success.astype(np.float64) + self.gamma * after - before
        return reward, success, success


class LanderIntentVecEnv(IntentVecEnv):
    """The domain's lander (flat, 5 zones, goal drawn per episode), 2 frames per step.

    Reward: gymnasium's shaping with the distance measured to the goal zone's centre, its
    engine costs, -100 on a crash, +100 on landing at rest in the goal zone (-50 outside)."""

    def __init__(self, n: int, seed: int = 0) -> None:
        from interface.domains.lander import FRAME_SKIP, MAX_STEPS, N_ZONES, flat_lunar_lander

        obs_space = spaces.Box(-np.inf, np.inf, (8 + N_ZONES,), np.float32)
        super().__init__(n, obs_space, spaces.Discrete(4), seed)
        self.max_steps = MAX_STEPS
        self.frame_skip = FRAME_SKIP
        self.envs = [flat_lunar_lander() for _ in range(n)]
        self.obs = np.zeros((n, 8))
        self.goals = np.zeros(n, np.int64)
        self.prev_shaping = np.zeros(n)

    def _shaping(self, o: np.ndarray, goal: int) -> float:
        from interface.domains.lander import ZONE_EDGES

        gx = 0.5 * (ZONE_EDGES[goal] + ZONE_EDGES[goal + 1])
        return float(
            -100 * np.hypot(o[0] - gx, o[1])
            - 100 * np.hypot(o[2], o[3])
            - 100 * abs(o[4])
            + 10 * o[6]
            + 10 * o[7]
        )

    def _reset_envs(self, idx: np.ndarray) -> None:
        from interface.domains.lander import N_ZONES

        for i in idx:
            g = int(self.rng.integers(0, N_ZONES))
            self.goals[i] = g
            o, _ = self.envs[i].reset(
                seed=int(self.rng.integers(0, 2**31 - 1)), options={"goal_zone": g}
            )
            self.obs[i] = o
            self.prev_shaping[i] = self._shaping(o, g)

    def _obs(self) -> np.ndarray:
        return lander_observation(self.obs, self.goals)

    def _step_envs(self, actions: np.ndarray):
        from interface.domains.lander import landing_outcome, zone_of

        n = self.num_envs
        reward, term, success = np.zeros(n), np.zeros(n, bool), np.zeros(n, bool)
        acts = np.asarray(actions).reshape(-1)
        for i in range(n):
            env, a = self.envs[i], int(acts[i])
            fuel = 0.0
            terminated = False
            for _ in range(self.frame_skip):
                o, _, terminated, _, _ = env.step(a)
                fuel += 0.3 if a == 2 else (0.03 if a in (1, 3) else 0.0)
                if terminated:
                    break
            self.obs[i] = o
            sh = self._shaping(o, int(self.goals[i]))
            r = sh - self.prev_shaping[i] - fuel
            self.prev_shaping[i] = sh
            crashed, at_rest = landing_outcome(env, o, terminated)
            if crashed:
                r, term[i] = -100.0, True
            elif at_rest:
                success[i] = zone_of(np.array([o[0]]))[0] == self.goals[i]
                r += 100.0 if success[i] else -50.0
                term[i] = True
            reward[i] = r
        return reward, term, success


INTENT_ENVS = {"nav": NavIntentVecEnv, "lander": LanderIntentVecEnv}


def evaluate_policy_success(domain: str, policy: PPOPolicy, episodes: int, seed: int) -> dict:
    """The PPO user driving its intent task directly (sampled actions): success and length."""
    env = INTENT_ENVS[domain](min(episodes, 64), seed=seed)
    rng = np.random.default_rng(seed + 1)
    obs = env.reset()
    succ, lens = [], []
    while len(succ) < episodes:
        obs, _, done, infos = env.step(policy.sample(obs, rng))
        for i in np.flatnonzero(done):
            succ.append(bool(infos[i]["is_success"]))
            lens.append(int(infos[i]["episode"]["l"]))
    return {
        "success_rate": float(np.mean(succ[:episodes])),
        "mean_length": float(np.mean(lens[:episodes])),
        "episodes": episodes,
        "seed": seed,
    }


def train_ppo_user(
    domain: str,
    timesteps: int | None,
    seed: int,
    out: Path,
    progress: bool = True,
    command: str = "",
    progress_log: Path | None = None,
    checkpoint_every: int = 0,
) -> dict:
    """Train the paper's PPO user; write <out>/<domain>.npz (+ .json), curve.json, curve.png.

    progress_log: append "timesteps success" about every 40K steps (for runs in the background).
    checkpoint_every: also save the actor every this many PPO updates (0: never) as
    <out>/checkpoints/<domain>_<timesteps>.npz (+ .json, no direct_eval) with the curve so far,
    so a run cut short still leaves a real policy to evaluate."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    if domain not in PAPER_PPO:
        raise ValueError(f"no PPO user task for domain {domain!r} (have {sorted(PAPER_PPO)})")
    st = PAPER_PPO[domain]
    total = int(timesteps or st.timesteps)
    env = INTENT_ENVS[domain](st.n_envs, seed=seed)
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=st.n_steps,
        ent_coef=st.ent_coef,
        seed=seed,
        device="cpu",
        policy_kwargs={"net_arch": list(st.net_arch), "activation_fn": torch.nn.ReLU},
        verbose=0,
    )
    curve: list[dict] = []
    log_every = max(1, 40_960 // (st.n_envs * st.n_steps))  # updates between log lines

    class Curve(BaseCallback):
        """Success and return of the episodes finished in each rollout."""

        def __init__(self) -> None:
            super().__init__()
            self.s: list[bool] = []
            self.r: list[float] = []

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "is_success" in info:
                    self.s.append(info["is_success"])
                    self.r.append(info["episode"]["r"])
            return True

        def _on_rollout_end(self) -> None:
            if self.s and progress_log is not None and len(curve) % log_every == 0:
                with open(progress_log, "a") as f:
                    f.write(f"{self.num_timesteps} {np.mean(self.s):.3f}\n")
            if self.s:
                curve.append(
                    {
                        "timesteps": int(self.num_timesteps),
                        "success_rate": float(np.mean(self.s)),
                        "mean_return": float(np.mean(self.r)),
                        "episodes": len(self.s),
                    }
                )
            self.s, self.r = [], []
            if checkpoint_every and len(curve) % checkpoint_every == 0:
                self._checkpoint()

        def _checkpoint(self) -> None:
            steps = int(self.num_timesteps)
            ckpt = out / "checkpoints"
            meta = {**base_meta(), "timesteps": steps, "train_wall_s": round(time.time() - t0, 1)}
            PPOPolicy.from_sb3(self.model, meta).save(ckpt / f"{domain}_{steps}.npz")
            (ckpt / "curve.json").write_text(json.dumps(curve, indent=1) + "\n")

    def base_meta() -> dict:
        return {
            "name": f"ppo-{domain}-seed{seed}",
            "domain": domain,
            "seed": seed,
            "timesteps": total,
            "n_envs": st.n_envs,
            "n_steps": st.n_steps,
            "ent_coef": st.ent_coef,
            "net_arch": list(st.net_arch),
            "activation": "relu",
            "command": command,
        }

    t0 = time.time()
    model.learn(total, callback=Curve(), progress_bar=progress)
    wall = time.time() - t0
    meta = {**base_meta(), "train_wall_s": round(wall, 1)}
    policy = PPOPolicy.from_sb3(model, meta)
    policy.meta["direct_eval"] = evaluate_policy_success(domain, policy, 1000, seed=10_000 + seed)
    out.mkdir(parents=True, exist_ok=True)
    policy.save(out / f"{domain}.npz")
    (out / "curve.json").write_text(json.dumps(curve, indent=1) + "\n")
    plot_ppo_curve(curve, domain, out / "curve.png")
    return policy.meta


def finish_checkpoint(checkpoint: Path, out: Path, episodes: int = 1000, command: str = "") -> dict:
    """Make a run's saved checkpoint the run's result, as `train_ppo_user` would have at the end.

    For a run stopped before its timesteps (a CPU budget): loads
    <run>/checkpoints/<domain>_<steps>.npz, measures `direct_eval` over `episodes` episodes
    (the same seeds as at the end of training), and writes <out>/<domain>.npz (+ .json, noting
    `stopped_at`), curve.json and curve.png with the curve up to that checkpoint."""
    policy = PPOPolicy.load(checkpoint)
    meta = policy.meta
    domain, steps = meta["domain"], int(meta["timesteps"])
    curve = json.loads((checkpoint.parent / "curve.json").read_text())
    curve = [c for c in curve if c["timesteps"] <= steps]
    meta["stopped_at"] = {
        "timesteps": steps,
        "checkpoint": checkpoint.name,
        "train_wall_s": meta["train_wall_s"],
        "finished_with": command,
    }
    meta["direct_eval"] = evaluate_policy_success(
        domain, policy, episodes, seed=10_000 + meta["seed"]
    )
    out.mkdir(parents=True, exist_ok=True)
    policy.save(out / f"{domain}.npz")
    (out / "curve.json").write_text(json.dumps(curve, indent=1) + "\n")
    plot_ppo_curve(curve, domain, out / "curve.png")
    return meta


def plot_ppo_curve(curve: list[dict], domain: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.plot([c["timesteps"] for c in curve], [c["success_rate"] for c in curve])
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate (training episodes)")
    ax.set_ylim(0, 1.02)
    ax.set_title(f"PPO simulated user, {domain} (sampled actions)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
