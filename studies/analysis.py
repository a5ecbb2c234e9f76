"""User-study analysis: the paper's Fig. 4a-c, Fig. 5b-c and Table III from an episode store.

`orbit analyze --db URL --out DIR` calls `analyze(url, out)`, which reads the study
through the store's API (`load_study`), computes the numbers (`compute_results`)
and writes `report.md`, `results.json` and one PNG per figure (`write_report`).

The computation works on plain data (`StudyData`), so a simulated study
(studies/simulate.py) and a real one go through exactly the same code.

What the paper specifies, and the choices made where it is silent:

- Fig. 4a (success rate per episode, mean and band across participants): the
  paper does not say how the per-episode 0/1 outcomes are smoothed. We take, for
  each participant, the success rate over a trailing window of
  `AnalysisConfig.window` episodes (default 10, shorter at the start), then the
  mean across participants and a Student-t confidence band
  (`AnalysisConfig.confidence`, default 95 %) of that mean. The offline (expert)
  user, if they also took part, is drawn dashed and kept out of the mean, as in
  the paper.
- Fig. 4b (per-participant ORBIT vs directional): the directional rate is over
  all of the participant's directional episodes (the interface does not adapt);
  the ORBIT rate is over the last `AnalysisConfig.orbit_last` fine-tuning
  episodes (default 50, the window the paper uses for Fig. 5). The paper does not
  say which ORBIT episodes its scatter uses.
- Fig. 4c: improvement = ORBIT rate - directional rate (as in 4b) against the L2
  distance between the mean calibration feature of the participant and the mean
  calibration feature of the offline (expert) user (paper's caption).
- Fig. 5b-c: positions visited while pursuing one goal (default: top right),
  with repeated states removed ("filtering out state transitions where
  consecutive states are identical", appendix); for ORBIT, the last 50 episodes
  of fine-tuning only (appendix). Fig. 5a (the environment) is drawn beside them.
- Table III: per Likert item, the mean answer with each interface and the
  p-value of a one-way repeated-measures ANOVA with the interface as the
  within-subject factor (pingouin.rm_anova); participants missing either answer
  are left out of that item's test.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from interface.dataset import Episode
from studies.protocol import SURVEY_ITEM_LENGTH

DIRECTIONAL = "directional"
ORBIT = "orbit"
INTERFACES = (DIRECTIONAL, ORBIT)
"""Interface kinds the study compares, in the order they are plotted and tabulated."""
INTERFACE_LABELS = {DIRECTIONAL: "Directional interface", ORBIT: "ORBIT"}
# The paper's colours: gray for the directional interface, orange for ORBIT.
INTERFACE_COLOURS = {DIRECTIONAL: "#7f7f7f", ORBIT: "#ff7f0e"}


@dataclass
class AnalysisConfig:
    """Knobs of the analysis (defaults follow the paper where it says, see module docstring)."""

    window: int = 10
    """Trailing window (episodes) of the per-participant success rate in Fig. 4a."""
    confidence: float = 0.95
    """Confidence level of the band across participants in Fig. 4a."""
    orbit_last: int = 50
    """ORBIT episodes (the last ones of fine-tuning) used in Fig. 4b/4c and the Fig. 5 heatmap."""
    heatmap_goal: int = 0
    """Goal whose pursuit Fig. 5b-c shows (navigation goal 0 = top-right corner, as in the
    paper)."""
    heatmap_bins: int = 24
    """Bins per axis of the occupancy heatmap (24 over the 1.2-wide arena: a bin is 0.05, about one
    navigation step, so consecutive positions fall in neighbouring bins)."""
    dpi: int = 130
    """Resolution of the PNG figures."""


@dataclass
class ParticipantData:
    """Everything the analysis needs about one participant of a study."""

    participant_id: int
    """Store id of the participant."""
    label: str
    """Opaque label from the store (never a name)."""
    order: tuple[str, ...] = ()
    """Phase order the participant went through (e.g. ("A", "B")); for the report only."""
    episodes: dict[str, list[Episode]] = field(default_factory=dict)
    """Interface kind -> that interface's episodes in the order they were run."""
    calibration_features: np.ndarray | None = None
    """(N, 128) the participant's calibration features (all calibrations in the study)."""
    survey: dict[str, dict[str, float]] = field(default_factory=dict)
    """Interface kind -> {Likert item -> answer}."""
    is_offline_user: bool = False
    """True for the user who generated the offline data (dashed in Fig. 4a, not in the means)."""
    simulated: bool = False
    """True when the commands (and survey answers) come from a simulated or recorded user."""

    def success(self, kind: str) -> np.ndarray:
        """(n_episodes,) float 0/1 outcomes with interface `kind`, in order."""
        return np.array([float(e.success) for e in self.episodes.get(kind, [])], dtype=np.float64)


@dataclass
class StudyData:
    """One study as the analysis sees it."""

    name: str
    domain: str
    participants: list[ParticipantData]
    reference_features: np.ndarray | None = None
    """(N, 128) calibration features of the offline (expert) user; Fig. 4c measures distances to
    them."""
    reference_label: str = ""
    """Who the reference features belong to (for the report)."""
    items: tuple[str, ...] = ()
    """Likert items in the order the survey asked them."""
    simulated: bool = False
    """True when the study was generated by `orbit simulate-study` (the report says so)."""
    notes: dict[str, Any] = field(default_factory=dict)
    """Free-form provenance shown in the report (e.g. the simulation's settings)."""

    @property
    def main_participants(self) -> list[ParticipantData]:
        """Participants that count in the means (everyone but the offline user)."""
        return [p for p in self.participants if not p.is_offline_user]


# ---------------------------------------------------------------------------------------
# numbers
# ---------------------------------------------------------------------------------------
def trailing_success_rate(success: np.ndarray, window: int) -> np.ndarray:
    """Success rate over the last `window` episodes (fewer at the start), per episode."""
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    s = np.asarray(success, dtype=np.float64)
    c = np.concatenate([[0.0], np.cumsum(s)])
    idx = np.arange(1, len(s) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def mean_and_band(curves: Sequence[np.ndarray], confidence: float) -> tuple[np.ndarray, ...]:
    """Mean across curves of unequal length, with a Student-t confidence band.

    Returns (mean, low, high, n) per episode index; where fewer than 2 curves
    reach an index, the band collapses onto the mean.
    """
    from scipy import stats

    if not curves:
        return tuple(np.zeros(0) for _ in range(4))
    t_max = max(len(c) for c in curves)
    m = np.full((len(curves), t_max), np.nan)
    for i, c in enumerate(curves):
        m[i, : len(c)] = c
    n = np.sum(~np.isnan(m), axis=0)
    mean = np.nanmean(m, axis=0)
    half = np.zeros(t_max)
    ok = n >= 2
    if ok.any():
        sd = np.nanstd(m[:, ok], axis=0, ddof=1)
        tq = stats.t.ppf(0.5 + confidence / 2, n[ok] - 1)
        half[ok] = tq * sd / np.sqrt(n[ok])
    return mean, mean - half, mean + half, n


def command_distance(features: np.ndarray | None, reference: np.ndarray | None) -> float:
    """L2 distance between the mean feature vectors (Fig. 4c's x-axis); nan if either is missing."""
    if features is None or reference is None or len(features) == 0 or len(reference) == 0:
        return float("nan")
    return float(np.linalg.norm(np.mean(features, axis=0) - np.mean(reference, axis=0)))


def visited_positions(episodes: Sequence[Episode]) -> np.ndarray:
    """(M, 2) positions of s_0 .. s_T over the episodes, with repeated states removed.

    A position equal to the one before it (the agent pushed into a wall or the
    border and did not move) is dropped, as in the paper's heatmaps.
    """
    out = []
    for e in episodes:
        traj = np.concatenate([e.states[:1], e.next_states], axis=0)[:, :2].astype(np.float64)
        keep = np.ones(len(traj), bool)
        keep[1:] = np.any(traj[1:] != traj[:-1], axis=1)
        out.append(traj[keep])
    return np.concatenate(out, axis=0) if out else np.zeros((0, 2))


@dataclass
class ParticipantSummary:
    """One row of the per-participant table (Fig. 4b/4c)."""

    participant_id: int
    label: str
    order: str
    is_offline_user: bool
    n_directional: int
    n_orbit: int
    directional_success: float
    orbit_success: float
    """Over the last `orbit_last` ORBIT episodes."""
    orbit_success_all: float
    """Over all ORBIT episodes."""
    improvement: float
    """orbit_success - directional_success."""
    command_distance: float
    """L2 distance of mean calibration features to the offline user's (nan if unknown)."""


def _rate(x: np.ndarray) -> float:
    return float(np.mean(x)) if len(x) else float("nan")


def participant_summaries(study: StudyData, cfg: AnalysisConfig) -> list[ParticipantSummary]:
    rows = []
    for p in study.participants:
        d = p.success(DIRECTIONAL)
        o = p.success(ORBIT)
        d_rate, o_rate = _rate(d), _rate(o[-cfg.orbit_last :])
        rows.append(
            ParticipantSummary(
                participant_id=p.participant_id,
                label=p.label,
                order="".join(p.order),
                is_offline_user=p.is_offline_user,
                n_directional=len(d),
                n_orbit=len(o),
                directional_success=d_rate,
                orbit_success=o_rate,
                orbit_success_all=_rate(o),
                improvement=o_rate - d_rate,
                command_distance=command_distance(p.calibration_features, study.reference_features),
            )
        )
    return rows


@dataclass
class SurveyRow:
    """One row of Table III."""

    item: str
    means: dict[str, float]
    """Interface kind -> mean answer."""
    n: int
    """Participants who answered the item for both interfaces (the ANOVA's subjects)."""
    f: float
    p: float
    """Repeated-measures ANOVA p-value (nan when it is undefined, e.g. no within-subject
    variance)."""


def survey_table(study: StudyData) -> list[SurveyRow]:
    """Table III: per item, the mean answer per interface and the rm-ANOVA p-value."""
    import pandas as pd
    import pingouin as pg

    people = study.main_participants
    items = list(study.items)
    for p in people:
        for answers in p.survey.values():
            items.extend(i for i in answers if i not in items)
    rows = []
    for item in items:
        means = {}
        for kind in INTERFACES:
            vals = [p.survey[kind][item] for p in people if item in p.survey.get(kind, {})]
            means[kind] = float(np.mean(vals)) if vals else float("nan")
        paired = [
            (p.participant_id, p.survey[DIRECTIONAL][item], p.survey[ORBIT][item])
            for p in people
            if item in p.survey.get(DIRECTIONAL, {}) and item in p.survey.get(ORBIT, {})
        ]
        f_val = p_val = float("nan")
        if len(paired) >= 2:
            diffs = np.array([o - d for _, d, o in paired])
            if np.ptp(diffs) > 0:  # zero residual variance leaves F undefined
                df = pd.DataFrame(
                    [{"subject": s, "interface": DIRECTIONAL, "value": d} for s, d, _ in paired]
                    + [{"subject": s, "interface": ORBIT, "value": o} for s, _, o in paired]
                )
                with warnings.catch_warnings():  # pingouin's own pandas deprecations
                    warnings.filterwarnings("ignore", message=".*inplace.*")
                    res = pg.rm_anova(data=df, dv="value", within="interface", subject="subject")
                pcol = "p_unc" if "p_unc" in res.columns else "p-unc"
                f_val, p_val = float(res["F"].iloc[0]), float(res[pcol].iloc[0])
        rows.append(SurveyRow(item=item, means=means, n=len(paired), f=f_val, p=p_val))
    return rows


@dataclass
class CurveData:
    """Fig. 4a data of one interface."""

    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    n: np.ndarray
    offline_user: np.ndarray | None
    """Trailing success rate of the offline user (dashed), if they took part."""


@dataclass
class StudyResults:
    """Everything the report shows, as numbers."""

    config: AnalysisConfig
    curves: dict[str, CurveData]
    participants: list[ParticipantSummary]
    survey: list[SurveyRow]
    heatmap_counts: dict[str, int]
    """Interface kind -> number of (de-duplicated) positions in its Fig. 5 heatmap."""
    heatmap_episodes: dict[str, int]
    correlation_distance_improvement: float
    """Pearson r between command distance and improvement across main participants (nan if < 3)."""
    update_s: dict[str, float] = field(default_factory=dict)
    """Fine-tuning update wall time (median, p90, n) when the episodes record it (meta
    "update_s")."""


def heatmap_episodes(study: StudyData, kind: str, cfg: AnalysisConfig) -> list[Episode]:
    """Episodes pursuing `cfg.heatmap_goal` with `kind`; ORBIT: only each participant's last
    `orbit_last`."""
    out = []
    for p in study.main_participants:
        eps = p.episodes.get(kind, [])
        if kind == ORBIT:
            eps = eps[-cfg.orbit_last :]
        out.extend(e for e in eps if e.goal == cfg.heatmap_goal)
    return out


def compute_results(study: StudyData, cfg: AnalysisConfig | None = None) -> StudyResults:
    cfg = cfg or AnalysisConfig()
    curves = {}
    for kind in INTERFACES:
        per_person = [
            trailing_success_rate(p.success(kind), cfg.window)
            for p in study.main_participants
            if p.episodes.get(kind)
        ]
        mean, lo, hi, n = mean_and_band(per_person, cfg.confidence)
        offline = [p for p in study.participants if p.is_offline_user and p.episodes.get(kind)]
        curves[kind] = CurveData(
            mean=mean,
            low=lo,
            high=hi,
            n=n,
            offline_user=trailing_success_rate(offline[0].success(kind), cfg.window)
            if offline
            else None,
        )
    rows = participant_summaries(study, cfg)
    main = [
        r
        for r in rows
        if not r.is_offline_user
        and not math.isnan(r.command_distance)
        and not math.isnan(r.improvement)
    ]
    corr = float("nan")
    if len(main) >= 3:
        x = np.array([r.command_distance for r in main])
        y = np.array([r.improvement for r in main])
        if np.ptp(x) > 0 and np.ptp(y) > 0:
            corr = float(np.corrcoef(x, y)[0, 1])
    heat = {k: heatmap_episodes(study, k, cfg) for k in INTERFACES}
    upd = np.array(
        [
            float(e.meta["update_s"])
            for p in study.participants
            for e in p.episodes.get(ORBIT, [])
            if e.meta.get("update_s") is not None
        ]
    )
    update_s = (
        {"median": float(np.median(upd)), "p90": float(np.percentile(upd, 90)), "n": int(len(upd))}
        if len(upd)
        else {}
    )
    return StudyResults(
        config=cfg,
        curves=curves,
        participants=rows,
        survey=survey_table(study),
        heatmap_counts={k: len(visited_positions(v)) for k, v in heat.items()},
        heatmap_episodes={k: len(v) for k, v in heat.items()},
        correlation_distance_improvement=corr,
        update_s=update_s,
    )


# ---------------------------------------------------------------------------------------
# figures (matplotlib, Agg backend: no display needed)
# ---------------------------------------------------------------------------------------
def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_success_curves(results: StudyResults, path: Path, dpi: int = 130) -> None:
    """Fig. 4a: success rate per episode, mean across participants with a confidence band."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    cfg = results.config
    for kind in INTERFACES:
        c = results.curves[kind]
        colour, label = INTERFACE_COLOURS[kind], INTERFACE_LABELS[kind]
        if len(c.mean):
            x = np.arange(1, len(c.mean) + 1)
            ax.plot(x, c.mean, color=colour, lw=2, label=f"{label} (mean of {int(c.n.max())})")
            ax.fill_between(
                x, np.clip(c.low, 0, 1), np.clip(c.high, 0, 1), color=colour, alpha=0.2, lw=0
            )
        if c.offline_user is not None:
            x = np.arange(1, len(c.offline_user) + 1)
            ax.plot(
                x, c.offline_user, color=colour, lw=1.5, ls="--", label=f"{label}, offline user"
            )
    ax.set_xlabel("episode")
    ax.set_ylabel(f"success rate (last {cfg.window} episodes)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"Success per episode ({int(cfg.confidence * 100)}% band across participants)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def _marker_legend(ax, results: StudyResults) -> None:
    from matplotlib.lines import Line2D

    c = INTERFACE_COLOURS[ORBIT]
    handles = [Line2D([], [], ls="", marker="o", ms=8, mfc=c, mec=c, label="participant")]
    if any(r.is_offline_user for r in results.participants):
        handles.append(
            Line2D([], [], ls="", marker="o", ms=8, mfc="none", mec=c, label="offline user")
        )
    ax.legend(handles=handles, loc="best", fontsize=8)


def _scatter_participants(ax, results: StudyResults, x_field: str, y_field: str) -> None:
    """One labelled marker per participant with both values defined (hollow: the offline user)."""
    for r in results.participants:
        x, y = getattr(r, x_field), getattr(r, y_field)
        if math.isnan(x) or math.isnan(y):
            continue
        ax.scatter(
            x,
            y,
            s=60,
            facecolors="none" if r.is_offline_user else INTERFACE_COLOURS[ORBIT],
            edgecolors=INTERFACE_COLOURS[ORBIT],
            linewidths=1.5,
            zorder=3,
        )
        ax.annotate(r.label, (x, y), fontsize=7, xytext=(4, 4), textcoords="offset points")


def plot_participant_scatter(results: StudyResults, path: Path, dpi: int = 130) -> None:
    """Fig. 4b: per participant, ORBIT success (y) against directional success (x)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.4, 4.4))
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls=":", label="equal")
    _scatter_participants(ax, results, "directional_success", "orbit_success")
    _marker_legend(ax, results)
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.02, 1.02)
    ax.set_aspect("equal")
    ax.set_xlabel("directional interface success rate")
    ax.set_ylabel(f"ORBIT success rate (last {results.config.orbit_last} episodes)")
    ax.set_title("Per participant")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def plot_distance_improvement(results: StudyResults, path: Path, dpi: int = 130) -> None:
    """Fig. 4c: ORBIT - directional success against the command distance to the offline user."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.0, 4.0))
    ax.axhline(0.0, color="0.6", lw=1, ls=":")
    _scatter_participants(ax, results, "command_distance", "improvement")
    _marker_legend(ax, results)
    r_val = results.correlation_distance_improvement
    title = "Improvement vs. distance to the offline user"
    if not math.isnan(r_val):
        title += f" (Pearson r = {r_val:.2f})"
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("L2 distance of mean calibration command signal")
    ax.set_ylabel("ORBIT - directional success rate")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def _draw_navigation(ax, goal: int | None) -> None:
    """Walls (capsules), doors and goal corners of the four-rooms arena."""
    from matplotlib.patches import Circle

    from interface.domains import navigation as nav

    h = nav.ARENA_HALF
    ax.plot([-h, h, h, -h, -h], [-h, -h, h, h, -h], color="k", lw=1.5)
    for x1, y1, x2, y2 in nav.WALL_SEGMENTS:
        # Line width in points that matches the capsule diameter in data units.
        ax.plot([x1, x2], [y1, y2], color="k", lw=4, solid_capstyle="round")
    for i, (gx, gy) in enumerate(nav.GOALS):
        if i == goal:
            ax.add_patch(Circle((gx, gy), nav.SUCCESS_RADIUS, fill=False, ls="-", color="#2ca02c"))
            ax.plot(gx, gy, marker="*", ms=18, color="#2ca02c", mec="k", mew=0.8, zorder=5)
        else:
            ax.add_patch(Circle((gx, gy), nav.SUCCESS_RADIUS, fill=False, ls=":", color="0.4"))
    ax.set_xlim(-h - 0.02, h + 0.02)
    ax.set_ylim(-h - 0.02, h + 0.02)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_heatmaps(study: StudyData, results: StudyResults, path: Path, dpi: int = 130) -> None:
    """Fig. 5: (a) the environment, (b) directional and (c) ORBIT state occupancy for one goal."""
    from matplotlib.patches import Circle

    from interface.domains import navigation as nav

    plt = _pyplot()
    cfg = results.config
    h = nav.ARENA_HALF
    edges = np.linspace(-h, h, cfg.heatmap_bins + 1)
    fig, axes = plt.subplots(1, 3, figsize=(12.5, 4.2), layout="constrained")
    ax = axes[0]
    _draw_navigation(ax, None)
    for i, (gx, gy) in enumerate(nav.GOALS):
        ax.add_patch(Circle((gx, gy), nav.SUCCESS_RADIUS, color="#2ca02c", alpha=0.3))
        ax.annotate(f"goal {i}", (gx, gy), ha="center", va="center", fontsize=8)
    for dx, dy in nav.DOOR_CENTRES:
        ax.plot(dx, dy, marker="s", ms=4, color="#1f77b4")
    ax.set_title("(a) four-rooms navigation: walls, doors (blue), goals", fontsize=9)
    hists = {}
    for kind in INTERFACES:
        pos = visited_positions(heatmap_episodes(study, kind, cfg))
        hists[kind], _, _ = (
            np.histogram2d(pos[:, 0], pos[:, 1], bins=[edges, edges])
            if len(pos)
            else (np.zeros((cfg.heatmap_bins, cfg.heatmap_bins)), None, None)
        )
    from matplotlib.colors import PowerNorm

    vmax = max(
        1.0,
        max(
            float(np.percentile(hh[hh > 0], 99)) if (hh > 0).any() else 1.0 for hh in hists.values()
        ),
    )
    # One colour scale for both panels (comparable), square-root so sparse visits stay visible.
    norm = PowerNorm(gamma=0.5, vmin=0, vmax=vmax)
    for ax, kind, tag in ((axes[1], DIRECTIONAL, "(b)"), (axes[2], ORBIT, "(c)")):
        hh = np.ma.masked_equal(hists[kind], 0)
        im = ax.pcolormesh(edges, edges, hh.T, cmap="Blues", norm=norm, shading="flat")
        _draw_navigation(ax, cfg.heatmap_goal)
        n_used = max(
            (min(cfg.orbit_last, len(p.episodes.get(ORBIT, []))) for p in study.main_participants),
            default=0,
        )
        which = "" if kind == DIRECTIONAL else f", last {n_used} episodes each"
        ax.set_title(
            f"{tag} {INTERFACE_LABELS[kind]}{which}\n{results.heatmap_episodes[kind]} episodes to "
            f"goal {cfg.heatmap_goal}, {results.heatmap_counts[kind]} positions",
            fontsize=9,
        )
    fig.colorbar(
        im, ax=axes[1:], shrink=0.8, label="visits per bin (repeated states removed; sqrt scale)"
    )
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(fig)


# ---------------------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------------------
FIGURES = {
    "success": "fig4a_success_per_episode.png",
    "scatter": "fig4b_orbit_vs_directional.png",
    "distance": "fig4c_improvement_vs_distance.png",
    "heatmap": "fig5_state_occupancy.png",
}


def _fmt(x: float, spec: str = ".2f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def _fmt_p(p: float) -> str:
    if math.isnan(p):
        return "n/a"
    return "<.0001" if p < 1e-4 else f"{p:.3f}"


def render_markdown(study: StudyData, results: StudyResults, command: str | None = None) -> str:
    cfg = results.config
    main = study.main_participants
    lines = [f"# User study report: {study.name}", ""]
    if command:
        lines += [f"Generated by `{command}`.", ""]
    if study.simulated:
        lines += [
            "> **SIMULATED STUDY.** No person took part: the participants are recorded-gaze users",
            "> replaying real X2T webcam gaze features, and **every survey answer below is "
            "simulated**",
            "> (generated by `orbit simulate-study`, not given by a person).",
            "",
        ]
    lines += [
        f"- domain: `{study.domain}`; participants: {len(main)}"
        + (" (+ the offline user)" if len(main) != len(study.participants) else ""),
        f"- offline (reference) user for Fig. 4c: {study.reference_label or 'unknown'}",
        f"- analysis settings: trailing window {cfg.window} episodes, {int(cfg.confidence * 100)}% "
        f"t-band, ORBIT rate over the last {cfg.orbit_last} episodes, heatmap goal "
        f"{cfg.heatmap_goal}",
    ]
    for k, v in study.notes.items():
        lines.append(f"- {k}: {v}")
    if results.update_s:
        u = results.update_s
        lines.append(
            f"- ORBIT fine-tuning update (Alg. 1, one per episode): median {u['median']:.2f} s, "
            f"90th percentile {u['p90']:.2f} s wall time over {u['n']} updates"
        )
    lines += [
        "",
        "## Fig. 4a: success rate per episode",
        "",
        f"![Fig. 4a]({FIGURES['success']})",
        "",
        "Mean across participants of each participant's trailing success rate, with a "
        f"{int(cfg.confidence * 100)}% Student-t band; dashed: the offline user (if present).",
        "",
    ]
    for kind in INTERFACES:
        c = results.curves[kind]
        if len(c.mean):
            lines.append(
                f"- {INTERFACE_LABELS[kind]}: {len(c.mean)} episodes; success rate over the last "
                f"{cfg.window} episodes, mean across participants {_fmt(float(c.mean[-1]))} "
                f"(band {_fmt(float(np.clip(c.low[-1], 0, 1)))} to "
                f"{_fmt(float(np.clip(c.high[-1], 0, 1)))})"
            )
    lines += [
        "",
        "## Fig. 4b / 4c: per participant",
        "",
        f"![Fig. 4b]({FIGURES['scatter']})",
        f"![Fig. 4c]({FIGURES['distance']})",
        "",
        "| participant | order | directional episodes | directional success | ORBIT episodes "
        f"| ORBIT success (last {cfg.orbit_last}, or all if fewer) | ORBIT success (all) | "
        "improvement "
        "| command distance |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results.participants:
        who = r.label + (" (offline user)" if r.is_offline_user else "")
        lines.append(
            f"| {who} | {r.order or '-'} | {r.n_directional} | {_fmt(r.directional_success)} "
            f"| {r.n_orbit} | {_fmt(r.orbit_success)} | {_fmt(r.orbit_success_all)} "
            f"| {_fmt(r.improvement, '+.2f')} | {_fmt(r.command_distance)} |"
        )
    lines += [
        "",
        f"Pearson r (command distance, improvement), main participants: "
        f"{_fmt(results.correlation_distance_improvement)}",
        "",
        "## Fig. 5: state occupancy",
        "",
        f"![Fig. 5]({FIGURES['heatmap']})",
        "",
        f"Positions visited in pursuit of goal {cfg.heatmap_goal} with repeated (identical "
        f"consecutive) states removed; ORBIT: each participant's last {cfg.orbit_last} episodes.",
        "",
        "## Table III: survey",
        "",
    ]
    if study.simulated:
        lines += ["**Simulated answers** (see above): these numbers say nothing about people.", ""]
    if results.survey:
        lines += [
            f"| item | p | {INTERFACE_LABELS[DIRECTIONAL]} | {INTERFACE_LABELS[ORBIT]} | n |",
            "|---|---|---|---|---|",
        ]
        for s in results.survey:
            lines.append(
                f"| {s.item} | {_fmt_p(s.p)} | {_fmt(s.means[DIRECTIONAL])} "
                f"| {_fmt(s.means[ORBIT])} | {s.n} |"
            )
        lines += [
            "",
            "Means on the 7-point Likert scale (1 = strongly disagree, 7 = strongly agree); "
            "p from a one-way repeated-measures ANOVA with the interface as the factor "
            "(pingouin.rm_anova); n = participants with both answers.",
        ]
    else:
        lines.append("No survey responses in the store.")
    return "\n".join(lines) + "\n"


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return [_jsonable(v) for v in x.tolist()]
    if isinstance(x, float):
        return None if math.isnan(x) else x
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    return x


def results_dict(study: StudyData, results: StudyResults) -> dict[str, Any]:
    return _jsonable(
        {
            "study": study.name,
            "simulated": study.simulated,
            "config": asdict(results.config),
            "curves": {
                k: {
                    "mean": c.mean,
                    "low": c.low,
                    "high": c.high,
                    "n": c.n,
                    "offline_user": c.offline_user,
                }
                for k, c in results.curves.items()
            },
            "participants": [asdict(r) for r in results.participants],
            "survey": [asdict(s) for s in results.survey],
            "heatmap_episodes": results.heatmap_episodes,
            "heatmap_positions": results.heatmap_counts,
            "correlation_distance_improvement": results.correlation_distance_improvement,
            "finetune_update_s": results.update_s,
            "figures": FIGURES,
        }
    )


def write_report(
    study: StudyData,
    out_dir: str | Path,
    cfg: AnalysisConfig | None = None,
    command: str | None = None,
) -> dict[str, Any]:
    """Compute everything and write report.md, results.json and the figures into out_dir.

    command: the command line that produced the report (written into report.md)."""
    cfg = cfg or AnalysisConfig()
    if not study.participants:
        raise ValueError(f"study {study.name!r} has no participants with episodes")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results = compute_results(study, cfg)
    plot_success_curves(results, out / FIGURES["success"], cfg.dpi)
    plot_participant_scatter(results, out / FIGURES["scatter"], cfg.dpi)
    plot_distance_improvement(results, out / FIGURES["distance"], cfg.dpi)
    if study.domain == "nav":
        plot_heatmaps(study, results, out / FIGURES["heatmap"], cfg.dpi)
    (out / "report.md").write_text(render_markdown(study, results, command), encoding="utf-8")
    summary = results_dict(study, results)
    (out / "results.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    return summary


# ---------------------------------------------------------------------------------------
# reading a study from the store
# ---------------------------------------------------------------------------------------
def _kind(interface_kind: str) -> str:
    """ "orbit:no_nda" -> "orbit": ablation variants count as ORBIT in a study."""
    return str(interface_kind).split(":")[0]


def load_study(store, study: str | int | None = None) -> StudyData:
    """A study's participants, episodes, calibrations and survey answers, via the store's API.

    study: a study id or name (default: the newest study with both directional and ORBIT
    sessions, else the newest study). The offline user is found
    through the protocol's `offline_study` (name) or `offline_study_id`: their
    calibration features are Fig. 4c's reference, and if they also took part in
    this study they are marked `is_offline_user`.
    """
    from studies.store.listing import find_study, list_participants, list_sessions, list_studies

    if study is None:  # the newest study that compares both interfaces (not an offline collection)
        for cand in reversed(list_studies(store)):
            kinds = {_kind(s["interface_kind"]) for s in list_sessions(store, cand["id"])}
            if {DIRECTIONAL, ORBIT} <= kinds:
                study = cand["id"]
                break
    info = find_study(store, study)
    proto = info["protocol"] or {}
    domain = str(proto.get("domain", "nav"))
    sessions = list_sessions(store, info["id"])
    if not sessions:
        raise ValueError(f"study {info['name']!r} (id {info['id']}) has no sessions")
    people = {
        p["id"]: p
        for p in list_participants(store, sorted({s["participant_id"] for s in sessions}))
    }

    # The offline (reference) user's calibrations.
    offline_info = None
    if proto.get("offline_study_id") is not None:
        offline_info = find_study(store, int(proto["offline_study_id"]))
    elif proto.get("offline_study"):
        try:
            offline_info = find_study(store, str(proto["offline_study"]))
        except Exception:  # the named offline study is not in this store
            offline_info = None
    reference, reference_label, offline_pids = None, "", set()
    if offline_info is not None:
        off_sessions = list_sessions(store, offline_info["id"])
        offline_pids = {s["participant_id"] for s in off_sessions}
        feats = [c.features for s in off_sessions for c in store.calibrations(s["id"])]
        if feats:
            reference = np.concatenate(feats, axis=0)
        labels = [
            p["label"] or f"participant {p['id']}"
            for p in list_participants(store, sorted(offline_pids))
        ]
        reference_label = (
            f"{', '.join(labels)} (study {offline_info['name']!r}, "
            f"{0 if reference is None else len(reference)} calibration samples)"
        )

    by_person: dict[int, ParticipantData] = {}
    for s in sessions:
        pid = s["participant_id"]
        p = people.get(pid, {"label": None, "kind": "human", "meta": {}})
        pd_ = by_person.get(pid)
        if pd_ is None:
            order = tuple(s["meta"].get("order") or p["meta"].get("order") or ())
            pd_ = by_person[pid] = ParticipantData(
                participant_id=pid,
                label=p["label"] or f"P{pid}",
                order=order,
                is_offline_user=pid in offline_pids,
                simulated=p["kind"] != "human",
            )
        for c in store.calibrations(s["id"]):
            pd_.calibration_features = (
                c.features
                if pd_.calibration_features is None
                else np.concatenate([pd_.calibration_features, c.features], axis=0)
            )
        kind = _kind(s["interface_kind"])
        for r in store.survey_responses(s["id"]):
            if r["value"] is not None:
                pd_.survey.setdefault(kind, {})[r["item"]] = float(r["value"])
    session_ids = [s["id"] for s in sessions]
    for e in store.iter_episodes(domain=domain, session_ids=session_ids):
        pd_ = by_person[int(e.meta["participant_id"])]
        pd_.episodes.setdefault(_kind(e.meta.get("interface_kind", "")), []).append(e)
    for pd_ in by_person.values():  # phase order from the sessions when no meta says it
        if not pd_.order:
            seen = []
            for s in sessions:
                if s["participant_id"] == pd_.participant_id and s["phase"] not in seen:
                    seen.append(s["phase"])
            pd_.order = tuple(seen)
    participants = [p for p in by_person.values() if p.episodes]
    survey = proto.get("survey") or {}
    notes: dict[str, Any] = {"store": store.display_url, "study id": info["id"]}
    if proto.get("simulation_command"):
        notes["simulated by"] = f"`{proto['simulation_command']}`"
    if proto.get("pretrain_s") is not None:
        notes["ORBIT pretraining wall time (s)"] = proto["pretrain_s"]
    sim = proto.get("simulation")
    if sim:
        notes["simulation"] = ", ".join(f"{k}={v}" for k, v in sim.items())
    return StudyData(
        name=info["name"],
        domain=domain,
        participants=participants,
        reference_features=reference,
        reference_label=reference_label,
        items=tuple(i[:SURVEY_ITEM_LENGTH] for i in survey.get("likert", ())),  # as stored
        simulated=bool(proto.get("simulated"))
        or (bool(participants) and all(p.simulated for p in participants)),
        notes=notes,
    )


def analyze(
    db_url: str,
    out_dir: str | Path,
    study: str | int | None = None,
    cfg: AnalysisConfig | None = None,
    command: str | None = None,
) -> dict[str, Any]:
    """`orbit analyze`: read the study from the store at db_url and write the report into
    out_dir."""
    from studies.store import EpisodeStore

    with EpisodeStore(db_url) as store:
        data = load_study(store, study)
    return write_report(data, out_dir, cfg, command)
