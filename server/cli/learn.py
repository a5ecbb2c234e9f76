"""Subcommands of `orbit` (see server/cli/__init__.py): ORBIT learning.

    orbit pretrain --db runs/offline.db --domain nav --out runs/orbit.pt [--variant V]
                   [--scale quick|cpu|paper] [--preset paper|tuned]
    orbit finetune --ckpt runs/orbit.pt --db runs/offline.db --episodes 200
                   --user ppo|scripted|recorded|store:...
    orbit ablate   --domain nav --scale cpu --seeds 3 --out results/table1 [--preset paper|tuned]
                   [--ray auto|local|ADDRESS]
    orbit recorded --target 5 --train 0,1,2,3,4,6,7 [--user store:<db-url>#<study>/<code>]
    orbit user train --domain nav --timesteps 3000000 --seed 0 --out runs/ppo_nav
    orbit user finish --checkpoint runs/ppo_nav/checkpoints/nav_600000.npz --out runs/ppo_nav

Training itself lives in interface/orbit; these commands parse arguments (a `store:` user
is resolved by studies/store/replay.py), read the store and write result files.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
import time
from pathlib import Path

import typer

PRESET_HELP = "paper (the appendix's values) | tuned (our deviations, chosen on validation)."
USER_HELP = (
    "ppo (the paper's simulated user) | scripted | recorded | store:<db-url>#<study>/<code> "
    "(default: ppo where the domain has one)."
)
STREAM_HELP = "test (reported numbers) | validation (for choices): interface/streams.py."
DEVICE_HELP = "auto (cuda when torch sees a GPU) | cpu | cuda: where the offline stages train."


def _threads(n: int) -> None:

    from interface.threads import limit_threads

    limit_threads(max(1, n))


GUARD_HELP = (
    "Fine-tune under the guard (interface/orbit/guard.py): keep the last policy that did well "
    "and swap back to it when online success falls clearly below it."
)
STORE_LOG_HELP = "Also log the guard's swaps back to this episode store (table policy_events)."
FORM_HELP = "Trust-region form (losses.TRUST_REGION_FORMS; default: the checkpoint's)."


def _log_guard_events(db: str, kind: str, label: str, events: list[dict], meta: dict) -> int:
    """The guard's events of one offline fine-tuning run -> policy_events rows of a store (one
    session, phase "finetune", for the run). Returns how many were written."""
    from studies.store import EpisodeStore

    with EpisodeStore(db) as store:
        pid = store.get_or_add_participant(kind, label)
        sid = store.start_session(pid, phase="finetune", interface_kind="orbit", meta=meta)
        for e in events:
            store.add_policy_event(pid, e["kind"], e["episode"], e, sid)
        store.end_session(sid)
    return len(events)


def _pretrain_steps(text: str | None) -> dict:
    """ "E,V,P[,H]" -> encoder/value/policy (/history-encoder) step overrides."""
    if not text:
        return {}
    parts = [int(x) for x in text.split(",")]
    if len(parts) not in (3, 4) or min(parts) < 1:
        raise typer.BadParameter("expected E,V,P or E,V,P,H (positive step counts)")
    names = ("encoder_steps", "value_steps", "policy_steps", "history_encoder_steps")
    return dict(zip(names, parts, strict=False))


def _command_line() -> str:
    return "orbit " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def _load_offline(db: str, domain: str, participants: list[int] | None = None):
    from studies.store import EpisodeStore

    with EpisodeStore(db) as store:
        kw = {}
        if participants:
            kw["participant_ids"] = participants
        data = store.load_dataset(domain, **kw)
    if data.n_episodes == 0:
        raise ValueError(f"the store {db} has no complete {domain} episodes")
    return data


def pretrain_cmd(
    db: str = typer.Option(
        ..., help="Episode store (SQLite path or SQLAlchemy URL) with the offline data."
    ),
    domain: str = typer.Option("nav", help="nav | pushing | lander."),
    out: Path = typer.Option(
        ..., help="Checkpoint path to write (a .jsonl loss log goes beside it)."
    ),
    variant: str = typer.Option(
        "orbit", help="orbit or a baseline/ablation (see interface/orbit/variants.py)."
    ),
    scale: str = typer.Option(
        "quick",
        help="quick | cpu (CPU reproduction, ~10 min) | paper (appendix step counts) | tiny.",
    ),
    seed: int = typer.Option(0, help="Seed for initialisation and sampling."),
    threads: int = typer.Option(1, help="torch CPU threads."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    preset: str = typer.Option("paper", help=PRESET_HELP),
    device: str = typer.Option("cpu", help=DEVICE_HELP),
) -> None:
    """Offline pretraining (Alg. 1 lines 1-3) from the episode store -> checkpoint."""
    from interface.orbit import get_variant, make_config, pretrain
    from interface.orbit.pretrain import resolve_device
    from interface.orbit.variants import offline_subset

    _threads(threads)
    try:
        device = resolve_device(device)  # before reading the store: a bad --device fails fast
        cfg = make_config(domain, variant, scale, preset)
        cfg.extra["command"] = _command_line()
        data = offline_subset(_load_offline(db, domain), get_variant(variant), seed)
        t0 = time.perf_counter()
        agent = pretrain(
            data,
            cfg,
            seed,
            log_path=out.with_suffix(".jsonl"),
            progress=sys.stderr.isatty(),
            device=device,
        )
    except ValueError as e:
        typer.echo(f"orbit pretrain: {e}", err=True)
        raise typer.Exit(2) from e
    agent.meta["db"] = db
    agent.save(out)
    summary = {
        "checkpoint": str(out),
        "log": str(out.with_suffix(".jsonl")),
        "domain": domain,
        "variant": variant,
        "scale": scale,
        "preset": preset,
        "seed": seed,
        "episodes": data.n_episodes,
        "steps": data.n_steps,
        "device": agent.meta["device"],
        "train_s": round(time.perf_counter() - t0, 1),
    }
    typer.echo(
        json.dumps(summary, indent=2)
        if as_json
        else f"trained {variant} on {data.n_episodes} {domain} episodes in "
        f"{summary['train_s']} s -> {out}"
    )


def finetune_cmd(
    ckpt: Path = typer.Option(..., help="Pretrained checkpoint."),
    db: str = typer.Option(
        ..., help="Episode store holding the offline data (50/50 batches, trust region)."
    ),
    episodes: int = typer.Option(200, help="Online episodes."),
    user: str = typer.Option(None, help=USER_HELP),
    participant: int = typer.Option(
        0, help="Recorded: X2T participant 0..7; simulated: projection seed."
    ),
    gaze_session: str = typer.Option("default", help="Recorded: X2T session replayed online."),
    seed: int = typer.Option(0, help="Seed."),
    out: Path = typer.Option(None, help="Learning-curve JSON (default: beside the checkpoint)."),
    save: Path = typer.Option(None, help="Also save the fine-tuned agent here."),
    threads: int = typer.Option(1, help="torch CPU threads."),
    beta4: float = typer.Option(
        None, help="Trust-region weight (default: the checkpoint's config)."
    ),
    trust_region_form: str = typer.Option(None, help=FORM_HELP),
    guard: bool = typer.Option(False, "--guard/--no-guard", help=GUARD_HELP),
    store: str = typer.Option(None, help=STORE_LOG_HELP),
    stream: str = typer.Option("test", help=STREAM_HELP),
) -> None:
    """Online fine-tuning (Alg. 1 lines 4-17) with a simulated or recorded-gaze user; logs the
    curve."""
    from interface.orbit import FineTuner, OrbitAgent
    from interface.orbit.agent import CheckpointError
    from interface.orbit.experiments import (
        evaluate_directional,
        guard_summary,
        run_online,
        smooth,
    )
    from interface.orbit.guard import GuardConfig
    from interface.users import make_user
    from studies.store.replay import is_store_user, store_user

    _threads(threads)
    try:
        agent = OrbitAgent.load(ckpt)
        domain = agent.cfg.domain
        offline = _load_offline(db, domain)
        if is_store_user(user):  # a study participant's stored gaze (studies/store/replay.py)
            u = store_user(user, domain)
        else:
            u = make_user(domain, user, participant, session=gaze_session)
        cfg = agent.cfg if beta4 is None else dataclasses.replace(agent.cfg, beta4=beta4)
        if trust_region_form is not None:
            cfg = dataclasses.replace(cfg, trust_region_form=trust_region_form)
        tuner = FineTuner(agent, offline, cfg, seed=seed, guard=GuardConfig() if guard else None)
    except (CheckpointError, ValueError, FileNotFoundError) as e:
        typer.echo(f"orbit finetune: {e}", err=True)
        raise typer.Exit(2) from e
    curve = run_online(
        agent, tuner, domain, u, episodes, seed, progress=sys.stderr.isatty(), stream=stream
    )
    directional = evaluate_directional(domain, u, 500, seed, stream)
    res = {
        "command": _command_line(),
        "checkpoint": str(ckpt),
        "user": u.describe(),
        "stream": stream,
        "beta4": cfg.beta4,
        "episodes": episodes,
        "curve": curve,
        "success_smoothed_20": smooth([c["success"] for c in curve]),
        "success_first50": sum(c["success"] for c in curve[:50]) / max(1, min(50, len(curve))),
        "success_last50": sum(c["success"] for c in curve[-50:]) / max(1, min(50, len(curve))),
        "directional_same_user": directional,
        "mean_update_s": sum(c["update_s"] for c in curve) / max(1, len(curve)),
        "trust_region_form": cfg.trust_region_form,
        "guard": guard_summary(tuner),
    }
    out = out or ckpt.with_name(ckpt.stem + "_finetune.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    if save:
        tuner.agent.save(save)
    if store and res["guard"] is not None:
        desc = u.describe()
        kind = "recorded" if desc.get("kind") == "recorded" else "simulated"
        label = f"{kind}-{json.dumps(desc, sort_keys=True)}"[:128]
        n = _log_guard_events(
            store, kind, label, res["guard"]["events"], {"command": res["command"]}
        )
        typer.echo(f"guard: {n} swap(s) back logged to {store}")
    typer.echo(
        f"fine-tuned {episodes} episodes: success first50 {res['success_first50']:.2f}, last50 "
        f"{res['success_last50']:.2f} (directional {directional['success_rate']:.2f}) -> {out}"
    )


def ablate_cmd(
    domain: str = typer.Option(
        "nav", help="nav (Table I) | lander | pushing (Table II: directional vs ORBIT)."
    ),
    scale: str = typer.Option(
        "quick", help="quick | medium | cpu (the CPU reproduction of Table I) | paper | tiny."
    ),
    seeds: int = typer.Option(3, help="Seeds 0..seeds-1 (each with its own offline dataset)."),
    only_seed: list[int] = typer.Option(
        [],
        help="Repeatable: run just these seeds (parallel processes "
        "may share --out; the table merges every finished cell).",
    ),
    out: Path = typer.Option(..., help="Output folder (ablation.json, ablation.md, logs/)."),
    variants: str = typer.Option(
        "",
        help="Comma-separated subset (default: all for nav but orbit_sampled; "
        "directional,orbit,orbit_sampled for lander).",
    ),
    episodes: int = typer.Option(500, help="Evaluation episodes per seed."),
    threads: int = typer.Option(1, help="torch CPU threads."),
    table_only: bool = typer.Option(
        False, help="Only rebuild ablation.md/json from the finished cells."
    ),
    preset: str = typer.Option("paper", help=PRESET_HELP),
    user: str = typer.Option(None, help="ppo | scripted (default: ppo where the domain has one)."),
    stream: str = typer.Option("test", help=STREAM_HELP),
    ray: str = typer.Option(
        None,
        "--ray",
        metavar="ADDRESS",
        help="Run each (variant, seed) as a Ray task: auto (a running cluster), local (start "
        "one here) or the head's address. Needs the 'cluster' extra; on several machines --out "
        "must be a shared folder (docs/deploy.md).",
    ),
    offline_episodes: int = typer.Option(
        100, help="Offline episodes per directional interface (paper: 100; fewer for smoke runs)."
    ),
    device: str = typer.Option("cpu", help=DEVICE_HELP),
) -> None:
    """Reproduce the ablation table: every variant x seeds, trained offline and evaluated."""
    from interface.orbit.experiments import run_ablation
    from interface.orbit.variants import VARIANTS, default_ablation

    _threads(threads)
    vs = [v for v in variants.split(",") if v] or default_ablation(domain)
    bad = [v for v in vs if v not in VARIANTS]
    if bad:
        typer.echo(
            f"orbit ablate: unknown variants {bad}; expected some of {list(VARIANTS)}", err=True
        )
        raise typer.Exit(2)
    if table_only:
        from interface.orbit.experiments import write_ablation_table

        write_ablation_table(out, domain, scale, vs, episodes, "")
        typer.echo((out / "ablation.md").read_text())
        return
    seed_list = list(only_seed) or list(range(seeds))
    if ray is not None:
        try:
            import ray as _ray  # noqa: F401
        except ImportError:
            typer.echo('orbit ablate: --ray needs Ray: pip install -e ".[cluster]"', err=True)
            raise typer.Exit(2) from None
    from interface.orbit.pretrain import resolve_device

    try:
        resolve_device(device, here=ray is None)
    except ValueError as e:
        typer.echo(f"orbit ablate: {e}", err=True)
        raise typer.Exit(2) from e
    t0 = time.perf_counter()

    def report(k: int, total: int, seed: int, variant: str, cell: dict) -> None:
        typer.echo(
            f"[{k}/{total}] {variant} seed {seed}: success {cell['success_rate']:.3f}, "
            f"length {cell['mean_length']:.1f}, train {cell.get('train_s', 0):.0f} s "
            f"({time.perf_counter() - t0:.0f} s in)",
            err=True,
        )

    try:
        run_ablation(
            domain,
            scale,
            seed_list,
            out,
            vs,
            episodes,
            _command_line(),
            progress=sys.stderr.isatty(),
            preset=preset,
            user_kind=user,
            stream=stream,
            offline_episodes=offline_episodes,
            ray_address=ray,
            threads=threads,
            report=report,
            device=device,
        )
    except ValueError as e:
        typer.echo(f"orbit ablate: {e}", err=True)
        raise typer.Exit(2) from e
    typer.echo((out / "ablation.md").read_text())
    typer.echo(f"wall {time.perf_counter() - t0:.0f} s -> {out}")


def recorded_cmd(
    target: int = typer.Option(
        5, help="X2T participant fine-tuned online (its 'default' session)."
    ),
    train: str = typer.Option(
        "0,1,2,3,4,6,7", help="Participants whose 'offline' session is the offline data."
    ),
    scale: str = typer.Option(
        "quick", help="quick | medium | cpu (the CPU reproduction of Table I) | paper | tiny."
    ),
    interfaces: int = typer.Option(
        12, help="Directional interfaces for the offline data (paper: 12 x 100)."
    ),
    episodes: int = typer.Option(200, help="Online fine-tuning episodes."),
    seed: int = typer.Option(0, help="Seed."),
    out: Path = typer.Option(Path("results/recorded"), help="Output folder."),
    threads: int = typer.Option(1, help="torch CPU threads."),
    pretrained: Path = typer.Option(
        None,
        help="Skip pretraining: fine-tune this checkpoint (an earlier "
        "run's pretrained.pt with the same --train, --scale, --seed).",
    ),
    beta4: float = typer.Option(
        None, help="Fine-tuning trust-region weight (default: the checkpoint's)."
    ),
    preset: str = typer.Option("paper", help=PRESET_HELP),
    stream: str = typer.Option("test", help=STREAM_HELP),
    trust_region_form: str = typer.Option(None, help=FORM_HELP),
    guard: bool = typer.Option(False, "--guard/--no-guard", help=GUARD_HELP),
    store: str = typer.Option(None, help=STORE_LOG_HELP),
    pretrain_steps: str = typer.Option(
        None,
        help="E,V,P[,H]: encoder / value / policy (/ joint history-encoder) pretraining steps "
        "instead of the scale's.",
    ),
    leave_one_out: bool = typer.Option(
        False,
        "--leave-one-out",
        help="For each of --participants: pretrain on the others, fine-tune on them; one table "
        "(out/leave_one_out.md/.json, out/curves/P<k>.png). Ignores --target/--train.",
    ),
    participants: str = typer.Option(
        "0,1,2,3,4,5,6,7", help="--leave-one-out: the participants (each held out once)."
    ),
    only_participant: list[int] = typer.Option(
        None,
        help="--leave-one-out, repeatable: hold out just these of --participants (each still "
        "pretrained on all the others), so parallel processes can share --out; the table "
        "merges every finished person.",
    ),
    episodes_per: int = typer.Option(100, help="Offline episodes per directional interface."),
    user: str = typer.Option(
        None,
        help="store:<db-url>#<study>/<code>: fine-tune with that study participant's stored gaze "
        "instead of X2T participant --target.",
    ),
    heldout_user: str = typer.Option(
        None,
        help="With --user: the same person's other recording (store:...), evaluated but never "
        "fine-tuned on (default: no held-out evaluation).",
    ),
    eval_episodes: int = typer.Option(500, help="Evaluation episodes of each score."),
    center: bool = typer.Option(
        False,
        "--center/--no-center",
        help="Centre every X2T session's gaze features on its own calibration "
        "(interface/users/recorded.py, CENTERING).",
    ),
) -> None:
    """Fig. 4a setting with recorded gaze: pretrain on some people, fine-tune on another."""
    from interface.orbit.agent import CheckpointError
    from interface.orbit.experiments import run_leave_one_out, run_recorded
    from interface.orbit.guard import GuardConfig
    from studies.store.replay import display_spec, is_store_user, store_user

    _threads(threads)
    overrides = _pretrain_steps(pretrain_steps)
    guard_cfg = GuardConfig() if guard else None
    # what fine-tuning and evaluation take alike, for one person or the leave-one-out
    common = dict(
        progress=sys.stderr.isatty(),
        beta4=beta4,
        trust_region_form=trust_region_form,
        guard=guard_cfg,
        stream=stream,
        config_overrides=overrides or None,
        eval_episodes=eval_episodes,
        center=center,
    )
    if leave_one_out:
        group = [int(p) for p in participants.split(",") if p.strip()]
        if len(group) < 2 or len(set(group)) != len(group):
            typer.echo("orbit recorded: --participants needs 2+ distinct ids", err=True)
            raise typer.Exit(2)
        try:
            res = run_leave_one_out(
                out,
                group,
                scale,
                preset,
                episodes,
                seed,
                _command_line(),
                interfaces=interfaces,
                episodes_per=episodes_per,
                only=only_participant or None,
                **common,
            )
        except (CheckpointError, ValueError) as e:
            typer.echo(f"orbit recorded: {e}", err=True)
            raise typer.Exit(2) from e
        if store:
            n = 0
            mine = set(only_participant or group)  # another process logs its own people
            for r in res["rows"]:
                k = r["participant"]
                if k not in mine:
                    continue
                run = json.loads((out / f"P{k}" / "recorded.json").read_text())
                events = (run.get("guard") or {}).get("events", [])
                n += _log_guard_events(
                    store, "recorded", f"x2t-P{k}", events, {"command": run["command"]}
                )
            typer.echo(f"guard: {n} swap(s) back logged to {store}")
        typer.echo((out / "leave_one_out.md").read_text())
        return
    people = [int(p) for p in train.split(",") if p.strip()]
    if not people or (user is None and target in people):
        typer.echo(
            "orbit recorded: --target must not be among --train (and --train is needed)", err=True
        )
        raise typer.Exit(2)
    if any(u is not None and not is_store_user(u) for u in (user, heldout_user)) or (
        heldout_user is not None and user is None
    ):
        typer.echo(
            "orbit recorded: --user and --heldout-user take store:<db-url>#<study>/<code> "
            "(--heldout-user only with --user)",
            err=True,
        )
        raise typer.Exit(2)
    try:
        people_kw = {}
        if user is not None:
            people_kw = dict(
                target_user=store_user(user, "nav"),
                heldout_user=None if heldout_user is None else store_user(heldout_user, "nav"),
                target_name=display_spec(user),
            )
        res = run_recorded(
            target,
            people,
            out,
            scale,
            interfaces,
            episodes_per,
            episodes,
            seed,
            _command_line(),
            pretrained=pretrained,
            preset=preset,
            **common,
            **people_kw,
        )
    except (CheckpointError, ValueError) as e:
        typer.echo(f"orbit recorded: {e}", err=True)
        raise typer.Exit(2) from e
    if store and res["guard"] is not None:
        n = _log_guard_events(
            store, "recorded", f"x2t-P{target}", res["guard"]["events"], {"command": res["command"]}
        )
        typer.echo(f"guard: {n} swap(s) back logged to {store}")
    held = res["target_heldout_session"]
    who = f"P{target}" if user is None else res["target_participant"]
    typer.echo(
        f"{who}: directional {res['directional_target']['success_rate']:.3f}, ORBIT pretrained "
        f"{res['orbit_pretrained_target']['success_rate']:.3f}, online first50 "
        f"{res['online_success_first50']:.2f} -> last50 {res['online_success_last50']:.2f}, "
        f"fine-tuned eval {res['orbit_finetuned_target_eval']['success_rate']:.3f}"
        + (
            f"; held-out recording: directional {held['directional']['success_rate']:.3f}, "
            f"pretrained {held['orbit_pretrained']['success_rate']:.3f}, "
            f"fine-tuned {held['orbit_finetuned']['success_rate']:.3f}"
            if held
            else ""
        )
        + f" -> {out}"
    )


def user_train_cmd(
    domain: str = typer.Option("nav", help="nav | lander (pushing keeps its scripted user)."),
    timesteps: int = typer.Option(
        None, help="Environment steps (default: the paper's, 3M nav / 1M lander)."
    ),
    seed: int = typer.Option(0, help="PPO seed."),
    out: Path = typer.Option(
        ...,
        help="Folder for <domain>.npz/.json, curve.json, curve.png (copy the .npz and .json into "
        "interface/users/ppo_policies/ to make it the default user).",
    ),
    threads: int = typer.Option(1, help="torch CPU threads."),
    checkpoint_every: int = typer.Option(
        0, help="Also save the policy every N PPO updates under <out>/checkpoints/ (0: never)."
    ),
    log: Path = typer.Option(
        None,
        help="Append 'timesteps success' about every 40K steps to this file, no progress bar "
        "(for runs in the background).",
    ),
) -> None:
    """Train the paper's PPO simulated user (SB3, 2 x 32 ReLU, entropy 0.01, sampled actions)."""
    from interface.users.ppo_train import train_ppo_user

    _threads(threads)
    try:
        meta = train_ppo_user(
            domain,
            timesteps,
            seed,
            out,
            progress=log is None,
            command=_command_line(),
            progress_log=log,
            checkpoint_every=checkpoint_every,
        )
    except ValueError as e:
        typer.echo(f"orbit user train: {e}", err=True)
        raise typer.Exit(2) from e
    ev = meta["direct_eval"]
    typer.echo(
        f"PPO user {domain}: {meta['timesteps']} steps in {meta['train_wall_s']} s; driving the "
        f"task directly: success {ev['success_rate']:.3f}, {ev['mean_length']:.1f} steps -> {out}"
    )


def user_finish_cmd(
    checkpoint: Path = typer.Option(
        ..., help="A run's <out>/checkpoints/<domain>_<steps>.npz (from --checkpoint-every)."
    ),
    out: Path = typer.Option(..., help="Folder for <domain>.npz/.json, curve.json, curve.png."),
    episodes: int = typer.Option(1000, help="Episodes of the direct evaluation."),
) -> None:
    """Make a stopped run's checkpoint its result: direct evaluation, policy files and curve."""
    from interface.users.ppo_train import finish_checkpoint

    try:
        meta = finish_checkpoint(checkpoint, out, episodes, command=_command_line())
    except (FileNotFoundError, KeyError) as e:
        typer.echo(f"orbit user finish: {e}", err=True)
        raise typer.Exit(2) from e
    ev = meta["direct_eval"]
    typer.echo(
        f"PPO user {meta['domain']} at {meta['timesteps']} steps: driving the task directly: "
        f"success {ev['success_rate']:.3f}, {ev['mean_length']:.1f} steps -> {out}"
    )


def register(app: typer.Typer) -> None:
    """Add this module's subcommands to the root app."""
    user_app = typer.Typer(help="Simulated users.", no_args_is_help=True)
    user_app.command("train")(user_train_cmd)
    user_app.command("finish")(user_finish_cmd)
    app.add_typer(user_app, name="user")
    app.command("pretrain")(pretrain_cmd)
    app.command("finetune")(finetune_cmd)
    app.command("ablate")(ablate_cmd)
    app.command("recorded")(recorded_cmd)
