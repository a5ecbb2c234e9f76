"""ORBIT hyperparameters: one dataclass, one preset per domain (paper appendix A-B).

Every field has a docstring; where the paper is silent the docstring says so and
names the choice made here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from interface.orbit.variants import TRAINED_VARIANTS, get_variant

SCALES = ("tiny", "quick", "medium", "cpu", "paper")


@dataclass
class OrbitConfig:
    """Everything that defines one ORBIT (or baseline) training run."""

    domain: str = "nav"
    """Domain registry name ("nav", "pushing", "lander")."""
    variant: str = "orbit"
    """Which algorithm/ablation (interface/orbit/variants.py)."""
    state_dim: int = 2
    """Environment state size."""
    n_actions: int = 4
    """Number of discrete actions (nav: 4 unit directions)."""
    command_dim: int = 128
    """User command size (128-D gaze features)."""

    # --- trajectory encoder e_phi and reward decoder d_psi (Sec. II-A, App. B)
    latent_dim: int = 2
    """k: size of the intent latent z (2 nav/pushing, 1 lander)."""
    traj_embed_hidden: int = 64
    """Width of the Linear+ReLU applied to (s_t, x_t) before the GRU."""
    traj_gru_hidden: int = 64
    """GRU width (64 nav, 512 pushing/lander)."""
    traj_dropout: float = 0.0
    """Dropout after the first ReLU of e_phi (0.5 pushing/lander, none nav)."""
    decoder_hidden: int = 32
    """Reward decoder: 2 hidden layers of this width."""
    beta1: float = 0.005
    """VIB weight on e_phi (0.005 nav, 0.05 pushing, 0.001 lander; 0.05 in the Q8 ablation)."""
    rpe_weighting: str = "thirds"
    """"thirds": mean(pos), mean(neg), mean(NDA) weighted 1/3 each (the paper's nav weighting).
    "halves": 1/2 pos, 1/6 neg, 1/6 NDA, 1/6 NDA on states whose reward was +1
    (lander/pushing; the paper lists the fourth term without its weight; 1/6 is our reading).
    Nav uses "halves" here (deviation): under "thirds" the only term that tells goals apart is
    NDA on success states, ~1% of the NDA mean, and e_phi(tau) merged the 4 goals into 2
    (nearest-centroid goal accuracy 0.57 after 8K steps; "halves" 0.74 after 4K; ORBIT 57% vs
    78% success at otherwise equal settings, results/diagnostics)."""
    use_nda: bool = True
    """Negative data augmentation (off in the Q4 ablation and during fine-tuning)."""
    rpe_pairs_per_step: int = 2
    """Sampled t' per (trajectory, t) for the negative and NDA terms; 0 = all pairs (exact).
    Positive terms are always computed exactly. The estimate of each mean is unbiased."""
    use_discriminator: bool = False
    """Success/failure latent discriminator (pushing only, App. C)."""
    discriminator_weight: float = 0.5
    """Weight on both discriminator terms (App. C)."""
    encoder_batch: int = 16
    """Sequences per trajectory-encoder step."""

    # --- values (IQL)
    value_hidden: int = 64
    """Q and V: 2 hidden layers of this width (64 nav, 256 pushing/lander)."""
    value_dropout: float = 0.01
    """Dropout in Q and V."""
    value_sigmoid: bool = False
    """Sigmoid value head (lander, whose rewards are 0/1)."""
    reward_scheme: str = "neg"
    """"neg": -1 per step, 0 on the success step (nav/pushing); "binary": 1 on success (lander)."""
    gamma: float = 0.99
    """Discount (paper silent; IQL's default)."""
    expectile: float = 0.8
    """IQL expectile tau."""
    target_tau: float = 0.005
    """Soft update rate of the target Q."""
    timeout_bootstraps: bool = True
    """True: a failed episode that ran out of time bootstraps V(s_T) (nav/pushing have no
    failure terminal). False: every episode end is terminal (lander crashes/lands)."""

    # --- history encoder e_eta and policy (Sec. II-B, App. A)
    history_window: int = 30
    """Sliding window of past (s, x) the history encoder sees (30 nav, 50 pushing, 200 lander)."""
    hist_hidden: int = 64
    """First hidden layer of each history-encoder factor network."""
    hist_hidden2: int = 64
    """Second hidden layer (512 pushing/lander)."""
    policy_batch_trajectories: int = 0
    """0: policy batches are `batch_size` steps drawn uniformly (e_eta evaluated on each step's
    window). k > 0: draw k trajectories with probability proportional to their length and
    batch_size/k steps uniformly within each (still uniform over steps), evaluate e_eta's
    per-step factors once per trajectory and form every window from prefix sums: W times
    fewer factor evaluations (lander: W = 200)."""
    policy_hidden: int = 64
    """Policy: 2 hidden layers of this width (64 nav, 256 pushing/lander)."""
    policy_dropout: float = 0.1
    """Dropout in the policy."""
    beta2: float = 1.0 / 3.0
    """AWR temperature: weights min(exp(A / beta2), awr_clip) (paper: 1/3 nav, 0.5 pushing, 0.02
    lander, i.e. inverse temperatures 3, 2 and 50). The paper writes e^{beta2 A}, but its values
    are the `beta` of rlkit's IQL trainer, used there as exp(adv / beta) (docs/design.md,
    "Corrections"). The "tuned" nav preset uses 0.5 (see TUNED_OVERRIDES)."""
    beta2_convention: str = "temperature"
    """How beta2 enters the AWR weight: "temperature" exp(A / beta2), what this code trains with;
    "inverse_temperature" exp(beta2 * A), what checkpoints of format version 1 were trained with
    (they load with that meaning, so they act and fine-tune as they were trained)."""
    beta3: float = 0.01
    """VIB weight on e_eta (0.01 nav ablations and lander, 0.1 nav user study, 0.02 pushing)."""
    awr_clip: float = 100.0
    """Clip of the AWR weight (rlkit IQL's clip_score = 100)."""
    greedy: bool = False
    """Act with the policy's argmax instead of sampling. Paper silent (its "we sample actions" is
    about the PPO simulated user). Nav samples: a greedy history-conditioned policy gets stuck on
    walls (nav BC: 4.6% greedy vs 48.8% sampled in our smoke run; cpu-scale ORBIT: see the
    orbit_greedy row of results/ablation_cpu), and the paper's BC (72.5%) matches a sampled policy.
    Lander acts greedily: when its AWR was BC (beta2 = 0.02 read as an inverse temperature),
    sampling replayed the directional interface's decoding errors (quick-scale checkpoints, 500
    validation episodes: greedy 85.0/60.2/73.4% vs sampled 59.4/42.8/55.0% on seeds 0/1/2;
    results/lander_quick). Tables also show the other action selection as its own row."""

    # --- optimisation
    lr: float = 3e-4
    """Adam learning rate (cosine for encoders/policy offline, constant for values)."""
    batch_size: int = 256
    """Transitions per value / policy step."""
    encoder_steps: int = 50_000
    """Trajectory-encoder (and history-encoder) steps (50K nav, 100K pushing)."""
    value_steps: int = 200_000
    """IQL steps (200K nav, 300K pushing)."""
    policy_steps: int = 200_000
    """Policy steps (200K nav). The history encoder trains jointly for the first
    `history_encoder_steps` of them (the appendix gives e_eta 50K steps and pi 200K); after
    that its embeddings are cached and only the policy head trains."""
    history_encoder_steps: int | None = None
    """Joint e_eta + pi steps; None = encoder_steps (the paper's 50K)."""

    # --- online fine-tuning (Alg. 1 lines 4-17)
    finetune_n: int = 20
    """n: encoder + value steps per episode."""
    finetune_m: int = 20
    """m: policy + history-encoder steps per episode."""
    finetune_lr: float = 3e-4
    """Constant Adam learning rate online (user-study appendix: 3e-4)."""
    beta4: float = 1.0
    """Trust-region weight KL(e_phi_bar || e_phi) on offline data (paper: 1). Nav uses 0, a
    deviation: with any trust region, 200 episodes of fine-tuning did not adapt to a new person.
    Recorded gaze, participant 5, cpu-scale checkpoint pretrained on the other 7 (58% before
    fine-tuning; results/diagnostics/finetune): 500-episode success after fine-tuning was
    37 / 26% (seeds 0 / 1) at beta4 = 1, 47% at 0.1, 24% at 0.01, and 99.6 / 99.0% at 0.
    A new simulated user (projection seed 1; 32% before): 31% at 1, 79% at 0.01, 83% at 0.
    Why (results/diagnostics/trust_region): the KL's 1 / sigma^2 curvature makes its gradient
    3-6x the RPE's from the first step, holding e_phi near e_phi_bar; with the paper preset's cpu
    checkpoint and a new PPO user, that was the best setting (67% vs 37% at 0)."""
    trust_region_form: str = "step_mean"
    """How the trust region KL(e_phi_bar || e_phi) is reduced over the offline half of a batch
    (losses.TRUST_REGION_FORMS). "step_mean": mean over valid steps of the per-step KL summed
    over latent dims (Eqn. 7 reads as a sum; the RPE and VIB beside it are means)."""
    finetune_pool: int = 64
    """Trajectories per half (offline/online) whose embeddings are refreshed for the m policy
    steps."""
    online_from_scratch: bool = False
    """Q10: online RL without offline pretraining (NDA on, decoder trained, beta4 = 0)."""
    online_steps_cap: int = 200
    """Q10: gradient steps per episode = min(previous episode length, this cap) (CPU budget)."""
    online_episodes: int = 500
    """Q10: number of online episodes."""

    log_every: int = 500
    """Write a loss line to the JSONL log every this many steps."""
    extra: dict = field(default_factory=dict)
    """Free-form notes stored in the checkpoint (scale name, command line...)."""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> OrbitConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown OrbitConfig fields in checkpoint: {sorted(unknown)}")
        return cls(**d)


PRESETS = ("paper", "tuned")
""""paper": the appendix's values, unchanged. "tuned": our deviations (TUNED_OVERRIDES), chosen
on the validation stream (interface/streams.py) and reported as their own labelled column."""

DOMAIN_PRESETS: dict[str, dict] = {
    # the paper's appendix values per domain
    "nav": dict(
        state_dim=2,
        n_actions=4,
        latent_dim=2,
        history_window=30,
        beta1=0.005,
        beta2=1.0 / 3.0,
        beta3=0.01,
        reward_scheme="neg",
        rpe_weighting="thirds",
        beta4=1.0,
    ),
    "pushing": dict(
        state_dim=4,
        n_actions=8,
        latent_dim=2,
        traj_gru_hidden=512,
        traj_dropout=0.5,
        history_window=50,
        hist_hidden2=512,
        value_hidden=256,
        policy_hidden=256,
        beta1=0.05,
        beta2=0.5,
        beta3=0.02,
        reward_scheme="neg",
        rpe_weighting="halves",
        use_discriminator=True,
        encoder_steps=100_000,
        value_steps=300_000,
        policy_steps=300_000,
    ),
    "lander": dict(
        state_dim=8,
        n_actions=4,
        latent_dim=1,
        traj_gru_hidden=512,
        traj_dropout=0.5,
        history_window=200,
        hist_hidden2=512,
        value_hidden=256,
        policy_hidden=256,
        beta1=0.001,
        beta2=0.02,
        beta3=0.01,
        reward_scheme="binary",
        value_sigmoid=True,
        rpe_weighting="halves",
        timeout_bootstraps=False,
        policy_batch_trajectories=16,
        greedy=True,
    ),
}

TUNED_OVERRIDES: dict[str, dict] = {
    # Chosen on validation episodes (the seeds interface/streams.py calls "validation"), with the
    # scripted user; results/diagnostics/README.md has the measurements:
    # - rpe_weighting "halves": under "thirds" e_phi(tau) merged the 4 goals into 2 (nearest-
    #   centroid goal accuracy 0.57 after 8K steps; "halves" 0.74 after 4K).
    # - beta2 0.5 (inverse temperature 2): in our four-rooms a wrong step has advantage ~ -1.6;
    #   full pipeline, seed-0 data, cpu scale: 81 / 88 / 88 / 88 % at inverse temperatures
    #   1 / 1.5 / 2 / 2.5.
    # - beta4 0: fine-tuning with the trust region did not adapt to a new person
    #   (results/diagnostics/finetune).
    "nav": dict(rpe_weighting="halves", beta2=0.5, beta4=0.0),
    "lander": dict(),
    "pushing": dict(),
}
TUNED_SHORT_SCALE_LR = 1e-3
"""The tuned preset's lr below paper scale: with ~2% of the paper's encoder steps, 3e-4 left the
reward decoder unable to tell matched from permuted latents after 1.5K steps; 1e-3 did by 1K."""

SCALE_STEPS: dict[str, dict] = {
    # paper: appendix B (the domain preset may raise these, e.g. pushing)
    "paper": {},
    # CPU budget (2 shared cores): about 10x fewer steps. Documented in results files.
    # Q10 online-from-scratch: 200 episodes, at most 10 gradient steps per episode (paper: 500
    # episodes, steps = previous episode length).
    # Scales change step counts only (the learning rate belongs to the preset).
    "quick": dict(
        encoder_steps=1_000,
        value_steps=6_000,
        policy_steps=6_000,
        history_encoder_steps=3_000,
        log_every=250,
        online_episodes=200,
        online_steps_cap=10,
    ),
    # The CPU reproduction of Table I (~10 min per ORBIT run on one core): 8% of the paper's
    # encoder steps, 50% of its value steps, 20% of its policy steps (e_eta joint for 15K of
    # them). Values get the most because the advantages that weight the policy need them:
    # quick's 6K left the AWR weights flat even with the true goal as the embedding (48%
    # success against 73% at 30K value steps, benchmarks/orbit_oracle.py).
    "cpu": dict(
        encoder_steps=4_000,
        value_steps=100_000,
        policy_steps=40_000,
        history_encoder_steps=15_000,
        log_every=1000,
        online_episodes=200,
        online_steps_cap=10,
    ),
    # ~4x quick (one ORBIT run in ~30 min on the shared CPU): 8% / 10% / 10% of the paper.
    "medium": dict(
        encoder_steps=4_000,
        value_steps=20_000,
        policy_steps=20_000,
        history_encoder_steps=6_000,
        log_every=500,
        policy_batch_trajectories=16,
        online_episodes=200,
        online_steps_cap=10,
    ),
    # unit tests
    "tiny": dict(
        encoder_steps=60,
        value_steps=120,
        policy_steps=120,
        log_every=20,
        batch_size=64,
        encoder_batch=8,
        online_episodes=4,
        online_steps_cap=2,
        finetune_n=3,
        finetune_m=3,
    ),
}

DOMAIN_SCALE_STEPS: dict[tuple[str, str], dict] = {
    # Lander networks are 8x wider (GRU 512, window 200): fewer steps fit the CPU budget.
    ("lander", "quick"): dict(
        encoder_steps=400, value_steps=6_000, policy_steps=6_000, history_encoder_steps=400
    ),
    # the lander cpu scale gives e_eta and the policy most of the steps
    ("lander", "cpu"): dict(
        encoder_steps=400,
        value_steps=6_000,
        policy_steps=20_000,
        history_encoder_steps=6_000,
        log_every=500,
    ),
}


def make_config(
    domain: str = "nav",
    variant: str = "orbit",
    scale: str = "paper",
    preset: str = "paper",
    **overrides,
) -> OrbitConfig:
    """The domain's values under `preset`, the scale's step counts, the variant's change, then
    explicit overrides (in that order)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {list(PRESETS)}")
    if domain not in DOMAIN_PRESETS:
        raise ValueError(f"unknown domain {domain!r}; expected one of {sorted(DOMAIN_PRESETS)}")
    if variant not in TRAINED_VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; expected one of {list(TRAINED_VARIANTS)}")
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}; expected one of {list(SCALES)}")
    kw: dict = dict(domain=domain, variant=variant)
    kw.update(DOMAIN_PRESETS[domain])
    if preset == "tuned":
        kw.update(TUNED_OVERRIDES[domain])
        if scale != "paper":
            kw["lr"] = TUNED_SHORT_SCALE_LR
    steps = dict(SCALE_STEPS[scale])
    if scale == "paper":
        steps = {}
    kw.update(steps)
    kw.update(DOMAIN_SCALE_STEPS.get((domain, scale), {}))
    kw.update(get_variant(variant).config)
    kw.update(overrides)
    kw.setdefault("extra", {})
    kw["extra"] = dict(kw["extra"], scale=scale, preset=preset)
    return OrbitConfig(**kw)
