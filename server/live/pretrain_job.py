"""Child process of a pretraining job: store -> TrajectoryDataset -> interface.orbit.pretrain ->
checkpoint.

    ORBIT_PRETRAIN_DB_URL=sqlite:///orbit.db \
        python -m server.live.pretrain_job --study offline_collection --out ck.pt

Reads the named study's complete episodes straight from the live database (with --center,
each centred on the calibration it was recorded with). The URL comes
from the environment (a password on the command line is visible to every user in `ps`);
`--db` still works for a URL without one. Logs and checkpoint metadata get the redacted URL.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

DB_URL_ENV = "ORBIT_PRETRAIN_DB_URL"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument(
        "--db",
        default=None,
        help=f"SQLAlchemy URL of the episode store (default: ${DB_URL_ENV})",
    )
    ap.add_argument(
        "--study", required=True, help="name of the study whose episodes are the offline data"
    )
    ap.add_argument("--out", required=True, help="checkpoint path to write")
    ap.add_argument("--scale", default="paper", help="interface.orbit.config scale preset")
    ap.add_argument("--seed", type=int, default=0)
    # The live study keeps the tuned preset (fine-tuning without the trust region, beta4 = 0):
    # with the paper's beta4 = 1 fine-tuning did not adapt to new people (issue 14,
    # results/diagnostics/finetune). This is what the server ran before presets existed.
    ap.add_argument("--preset", default="tuned", help="interface.orbit.config preset")
    ap.add_argument(
        "--center",
        action="store_true",
        help="centre every episode's gaze on the calibration it was recorded with "
        "(interface/centering.py); live sessions then centre theirs on the participant's",
    )
    a = ap.parse_args(argv)
    db_url = a.db or os.environ.get(DB_URL_ENV)
    if not db_url:
        ap.error(f"give --db or set {DB_URL_ENV}")

    from server.live.records import StudyRecords
    from studies.store import EpisodeStore, redacted_url

    # torch (seconds to import) only once the data is there: a wrong study fails fast
    shown = redacted_url(db_url)
    with EpisodeStore(db_url) as store:
        records = StudyRecords(store)
        study = records.study_by_name(a.study)
        if study is None:
            print(f"error: no study named {a.study!r} in {shown}", file=sys.stderr)
            return 2
        sids = [
            s["session_id"]
            for p in records.participants(study["id"])
            for s in records.session_summaries(p.participant_id)
        ]
        data = store.load_dataset("nav", session_ids=sids) if sids else None
        if data is None or data.n_episodes == 0:
            print(
                f"error: study {a.study!r} has no complete episodes to pretrain on", file=sys.stderr
            )
            return 2
        targets: tuple[str, ...] = ()
        if a.center:
            try:
                data = records.centered_dataset(data)
                target_sets = records.episode_center_targets(data.meta)
            except ValueError as e:
                print(f"error: {e}", file=sys.stderr)
                return 2
            if len(target_sets) > 1:  # their centres are not the same point of the screen
                print(
                    f"error: the study's calibrations were taken over different targets "
                    f"({sorted(target_sets)}), so their centres are not comparable; centre "
                    "only a study calibrated on one set of targets, or pretrain without --center",
                    file=sys.stderr,
                )
                return 2
            (targets,) = target_sets
    print(json.dumps({"episodes": data.n_episodes, "steps": data.n_steps}), flush=True)

    from interface.centering import CENTERED_KEY, TARGETS_KEY
    from interface.orbit.config import make_config
    from interface.orbit.pretrain import pretrain
    from interface.threads import limit_threads

    limit_threads(1)
    extra = {CENTERED_KEY: True, TARGETS_KEY: list(targets)} if a.center else {}
    cfg = make_config("nav", "orbit", a.scale, a.preset, extra=extra)
    agent = pretrain(data, cfg, seed=a.seed, progress=False)
    agent.meta = {**agent.meta, "source_study": a.study, "db": shown}
    agent.save(a.out)
    # Beside the checkpoint, what it was trained on: the live server takes its offline data for
    # fine-tuning from the same study when the protocol names none (LiveContext.offline_study).
    info = {
        "source_study": a.study,
        "episodes": data.n_episodes,
        "steps": data.n_steps,
        "scale": a.scale,
        "seed": a.seed,
        "centered_commands": a.center,
        "center_targets": list(targets) if a.center else None,
    }
    Path(a.out).with_suffix(".json").write_text(json.dumps(info, indent=2))
    print(json.dumps({"checkpoint": a.out}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
