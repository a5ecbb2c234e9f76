"""Mutation testing on demand (not part of CI): mutmut over the code whose bugs matter most.

    nice -n 19 python scripts/mutation.py                 # every group, this checkout's tests
    nice -n 19 python scripts/mutation.py orbit store     # some groups
    python scripts/mutation.py --list                     # what each group mutates and runs

Each group mutates a few files (or, for the store, only its write path) and runs only the
fast test files that exercise them, so a group finishes in minutes to tens of minutes on
two shared cores. It works in a scratch copy of the tracked and untracked-but-not-ignored
files (`--work`, default /tmp/orbit-mutation/<group>), so the checkout is never touched, and
writes its report to results/mutation/<group>/ (or `--out`):

    stats.json      mutmut's counts (killed, survived, no_tests, timeout, ...) and the score
    survivors.txt   every surviving mutant with its diff (`mutmut show`)
    results.txt     `mutmut results --all true` (each mutant's status)

Score = killed / (killed + survived + no_tests): a mutant no selected test runs counts as a
survivor, and a timeout counts as killed (the mutant changed behaviour enough to hang).
Needs `pip install -e .[dev]` (mutmut) and, for the store group's PostgreSQL cases,
ORBIT_TEST_POSTGRES_URL (without it they are skipped and only SQLite is exercised).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Slow tests of tests/test_orbit_training.py (a module-scoped pretrained agent takes ~20 s to
# build in every forked mutant, plus whole-pipeline runs): deselected so a mutant takes seconds.
ORBIT_TRAINING_FAST = (
    "not (checkpoint_round_trip or finetune_batches or finetune_without_trust "
    "or finetune_freezes or finetune_from_worker or short_training or ablation_reuses "
    "or variants_train_and_act or online_from_scratch or pushing_pretrain)"
)

ORBIT_FUNCTIONS = {
    # every function and method, less the JSONL logger and the Q8 end-to-end ablation;
    # mutmut leaves @torch.no_grad() functions alone (advantage_weights, embed_trajectories,
    # history_embeddings, OrbitInterface.act): --issue-mutants covers those by hand
    "interface.orbit.pretrain": [
        "cosine",
        "soft_update",
        "encoder_loss",
        "train_trajectory_encoder",
        "full_embedding",
        "ValueConditioning.__call__",
        "value_conditioning",
        "iql_losses",
        "train_values",
        "policy_step_loss",
        "history_posteriors_prefix",
        "prefix_policy_loss",
        "sample_steps_by_trajectory",
        "train_policy",
        "pretrain",
    ],
    "interface.orbit.finetune": ["half_and_half", "FineTuner.*"],
    "interface.orbit.data": ["TrajectoryTensors.*", "merge"],
    "interface.orbit.agent": [
        "uses_history_encoder",
        "uses_trajectory_encoder",
        "OrbitAgent.*",
        "OrbitInterface.*",
    ],
    "interface.orbit.losses": ["*"],
}


def mutant_globs(functions: dict[str, list[str]]) -> list[str]:
    """mutmut's names: module.x_function__mutmut_N and module.xǁClassǁmethod__mutmut_N."""
    out = []
    for module, names in functions.items():
        for name in names:
            if name == "*":
                out.append(f"{module}.*__mutmut_*")
            elif "." in name:
                cls, meth = name.split(".")
                out.append(f"{module}.x\u01c1{cls}\u01c1{meth}__mutmut_*")
            else:
                out.append(f"{module}.x_{name}__mutmut_*")
    return out


STORE_WRITE_PATH = [
    "add_participant",
    "add_study",
    "start_session",
    "end_session",
    "add_calibration",
    "add_episode",
    "add_episodes",
    "_episode_payload",
    "_insert_steps",
    "open_episode",
    "append_steps",
    "_append_rows",
    "append_step",
    "finish_episode",
    "abort_episode",
    "end_episode",
    "abort_open_episodes",
    "_open_header",
    "_close_episode",
    "_close_in",
    "_write",
    "add_survey_response",
]
STORE_CODEC_WRITE = ["f32_array", "int_array", "pack_vectors", "pack_steps"]
"""The write half of the store's codec (studies/store/codec.py; split out of store.py)."""


DISABLED = ["string"]
"""String mutants (error messages, log keys, progress-bar labels) are left out: they were most of
the mutants and none of them changes what is learnt or stored."""

LOGGING_LINES = [
    r"^\s*log\.log\(",
    r"^\s*logs\.update\(",
    r"^\s*logs\[",
    r"^\s*enc_logs\[",
    r"^\s*if step % cfg\.log_every",
]
"""Lines that only write training logs (regexes; mutmut skips the statements they start)."""


@dataclass
class Group:
    files: list[str]
    tests: list[str]
    """pytest arguments selecting the tests (files, -k expressions)."""
    mutants: list[str]
    """mutmut name globs to run (empty: every mutant of `files`)."""
    new_tests: list[str]
    """Test files of this branch (issue 19) added when they exist."""
    sample: int = 1
    """Run every mutant whose number is a multiple of this (1, 2, 5, 10, 20 or 50): a systematic
    sample, the same mutants before and after a change of the tests (`--sample` overrides it)."""


SAMPLE_SUFFIX = {1: "*", 2: "*[02468]", 5: "*[05]", 10: "*0", 20: "*[02468]0", 50: "*[05]0"}
"""Globs on mutmut's mutant number (`name__mutmut_N`) that keep multiples of the sample step."""


def sampled(globs: list[str], step: int) -> list[str]:
    if step not in SAMPLE_SUFFIX:
        raise SystemExit(f"--sample must be one of {sorted(SAMPLE_SUFFIX)}, got {step}")
    return [g.removesuffix("__mutmut_*") + "__mutmut_" + SAMPLE_SUFFIX[step] for g in globs]


GROUPS: dict[str, Group] = {
    "orbit": Group(
        files=[
            "interface/orbit/pretrain.py",
            "interface/orbit/finetune.py",
            "interface/orbit/data.py",
            "interface/orbit/agent.py",
            "interface/orbit/losses.py",
        ],
        tests=["tests/test_orbit_losses.py", "tests/test_orbit_training.py"],
        mutants=mutant_globs(ORBIT_FUNCTIONS),
        sample=5,
        new_tests=[
            "tests/test_wiring_learning.py",
            "tests/test_wiring_agent.py",
            "tests/test_wiring_data.py",
            "tests/test_wiring_encoder_vib.py",
            "tests/test_finetune_work.py",
            "tests/test_trust_region.py",
            "tests/test_gru_time_major.py",
        ],
    ),
    "store": Group(
        files=["studies/store/store.py", "studies/store/codec.py", "studies/store/engine.py"],
        tests=["tests/test_store.py"],
        mutants=[f"studies.store.store.x*{name}__mutmut_*" for name in STORE_WRITE_PATH]
        + [f"studies.store.codec.x_{name}__mutmut_*" for name in STORE_CODEC_WRITE]
        + ["studies.store.engine.x_write_transaction__mutmut_*"],
        new_tests=[
            "tests/test_wiring_store.py",
            "tests/test_store_records.py",
            "tests/test_store_episode_fields.py",
            "tests/test_store_error_messages.py",
            "tests/test_store_insert_paths.py",
        ],
        sample=5,
    ),
    "export": Group(
        files=["server/routers/export.py"],
        tests=["tests/test_server.py::test_export_contains_every_row"],
        mutants=["server.routers.export.*__mutmut_*"],
        new_tests=[
            "tests/test_wiring_export.py",
            "tests/test_export_contents.py",
            "tests/test_export_main.py",
            "tests/test_export_empty_study.py",
        ],
    ),
}


ISSUE_MUTANTS = [
    # (what, file, original text, mutated text, test files run against it)
    (
        "advantage sign flipped (V - Q)",
        "interface/orbit/pretrain.py",
        "adv = torch.minimum(q1, q2).gather(1, a[:, None]).squeeze(1) - agent.v(s, c)",
        "adv = agent.v(s, c) - torch.minimum(q1, q2).gather(1, a[:, None]).squeeze(1)",
        ["tests/test_wiring_learning.py"],
    ),
    (
        "maximum instead of minimum over the target twin Q (iql_losses)",
        "interface/orbit/pretrain.py",
        "q_tgt = torch.minimum(q1t, q2t)",
        "q_tgt = torch.maximum(q1t, q2t)",
        ["tests/test_wiring_learning.py"],
    ),
    (
        "maximum instead of minimum over the target twin Q (advantage_weights)",
        "interface/orbit/pretrain.py",
        "adv = torch.minimum(q1, q2)",
        "adv = torch.maximum(q1, q2)",
        ["tests/test_wiring_learning.py"],
    ),
    (
        "expectile loss arguments swapped (iql_losses)",
        "interface/orbit/pretrain.py",
        "lv = L.expectile_loss(q_tgt, v_s, cfg.expectile)",
        "lv = L.expectile_loss(v_s, q_tgt, cfg.expectile)",
        ["tests/test_wiring_learning.py"],
    ),
    (
        "confusion term removed from the encoder loss",
        "interface/orbit/pretrain.py",
        "            loss = loss + cfg.discriminator_weight * conf\n",
        "",
        ["tests/test_wiring_learning.py"],
    ),
    (
        "trust region against the live encoder instead of the frozen one",
        "interface/orbit/finetune.py",
        # main caches the frozen posteriors (FineTuner._frozen_posteriors): the live encoder
        # there is the issue's mutation now
        "mu, std, _ = self.frozen_encoder(",
        "mu, std, _ = self.agent.traj_encoder(",
        ["tests/test_wiring_learning.py"],
    ),
    (
        "decoder dropped from the Q10 optimiser",
        "interface/orbit/finetune.py",
        "list(a.decoder.parameters()) if scratch else []",
        "[]",
        ["tests/test_wiring_learning.py"],
    ),
    (
        "timeout_bootstraps inverted",
        "interface/orbit/data.py",
        "if not cfg.timeout_bootstraps:",
        "if cfg.timeout_bootstraps:",
        ["tests/test_wiring_data.py"],
    ),
    (
        '"neg" reward scheme replaced by the binary one',
        "interface/orbit/data.py",
        "value_rewards = (labels - 1.0) * mask",
        "value_rewards = labels.clone()",
        ["tests/test_wiring_data.py"],
    ),
    (
        "strict=True -> strict=False when loading a checkpoint's state dict",
        "interface/orbit/agent.py",
        'agent.load_state_dict(ck["state_dict"], strict=True)',
        'agent.load_state_dict(ck["state_dict"], strict=False)',
        ["tests/test_wiring_agent.py"],
    ),
    (
        "act's state window not rolled",
        "interface/orbit/agent.py",
        "self.win_s = torch.roll(self.win_s, -1, 1)\n",
        "\n",
        ["tests/test_wiring_agent.py"],
    ),
    (
        "end_episode's tail written in its own transaction (before the closing one)",
        "studies/store/store.py",
        "        with self._write() as conn:\n"
        "            if tail is not None and len(np.asarray(tail[3])):\n"
        "                self._append_rows(conn, episode_id, t0, *tail)\n",
        "        if tail is not None and len(np.asarray(tail[3])):\n"
        "            self.append_steps(episode_id, t0, *tail)\n"
        "        with self._write() as conn:\n",
        ["tests/test_wiring_store.py"],
    ),
    (
        "end_episode's tail written in its own transaction (nested)",
        "studies/store/store.py",
        "                self._append_rows(conn, episode_id, t0, *tail)",
        "                self.append_steps(episode_id, t0, *tail)",
        ["tests/test_wiring_store.py"],
    ),
    (
        "export: next_states written into the state columns",
        "server/routers/export.py",
        "block[:, 2 : 2 + sd] = np.asarray(e.states, np.float64)[:n]",
        "block[:, 2 : 2 + sd] = np.asarray(e.next_states, np.float64)[:n]",
        ["tests/test_wiring_export.py"],
    ),
    (
        "export: floats written with 7 significant digits (float32 needs 9)",
        "server/routers/export.py",
        '",%d,%.9g" + ",%.9g" * cd',
        '",%d,%.9g" + ",%.7g" * cd',
        ["tests/test_wiring_export.py"],
    ),
]
"""The single-line mutations listed in issue 19 (and two found while fixing it)."""


KILLED_SURVIVORS = [
    # survivors of results/mutation/<group>/ (mutmut's name), each killed by a test written after
    # that run: (what, file, original text, mutated text, test files)
    (
        "store add_calibration__mutmut_40: the no-targets message replaced by None",
        "studies/store/store.py",
        'raise StoreError("calibration samples need targets_xy or target_labels (or both)")',
        "raise StoreError(None)",
        ["tests/test_store_error_messages.py"],
    ),
    (
        "store add_survey_response__mutmut_10: the non-finite message replaced by None",
        "studies/store/store.py",
        "\n        if value is not None and not math.isfinite(float(value)):\n"
        '            raise StoreError(f"survey item {item!r}: value must be finite, got {value}")',
        "\n        if value is not None and not math.isfinite(float(value)):\n"
        "            raise StoreError(None)",
        ["tests/test_store_error_messages.py"],
    ),
    (
        "store codec pack_steps__mutmut_5: the states array unnamed in its shape error",
        "studies/store/codec.py",
        's = pack_vectors(states, "states", (n, state_dim))',
        "s = pack_vectors(states, None, (n, state_dim))",
        ["tests/test_store_error_messages.py"],
    ),
    (
        "store _insert_steps__mutmut_5: SQLite/PostgreSQL sent down the Core path, others down "
        "the driver path",
        "studies/store/store.py",
        "        if mark is None:\n            conn.execute(",
        "        if mark is not None:\n            conn.execute(",
        ["tests/test_store_insert_paths.py"],
    ),
    (
        "store _insert_steps__mutmut_10: the Core path builds dict(None)",
        "studies/store/store.py",
        "[dict(zip(self._STEP_COLUMNS, p, strict=True)) for p in params]",
        "[dict(None) for p in params]",
        ["tests/test_store_insert_paths.py"],
    ),
    (
        "store _insert_steps__mutmut_15: the Core path zips the columns without the values",
        "studies/store/store.py",
        "[dict(zip(self._STEP_COLUMNS, p, strict=True)) for p in params]",
        "[dict(zip(self._STEP_COLUMNS, strict=True)) for p in params]",
        ["tests/test_store_insert_paths.py"],
    ),
    (
        "export main__mutmut_5: --study-id made optional",
        "server/routers/export.py",
        'ap.add_argument("--study-id", type=int, required=True)',
        'ap.add_argument("--study-id", type=int, required=None)',
        ["tests/test_export_main.py"],
    ),
    (
        "export main__mutmut_10: the --out option unnamed",
        "server/routers/export.py",
        'ap.add_argument("--out", required=True)',
        "ap.add_argument(None, required=True)",
        ["tests/test_export_main.py"],
    ),
    (
        "export main__mutmut_15: the arguments not parsed",
        "server/routers/export.py",
        "a = ap.parse_args(argv)",
        "a = None",
        ["tests/test_export_main.py"],
    ),
    (
        "export main__mutmut_20: the missing-database message replaced by None",
        "server/routers/export.py",
        'ap.error(f"set {DB_URL_ENV}")',
        "ap.error(None)",
        ["tests/test_export_main.py"],
    ),
    (
        "export main__mutmut_25: the store and records not passed",
        "server/routers/export.py",
        "SimpleNamespace(store=store, records=StudyRecords(store)), a.study_id, Path(a.out)",
        "a.study_id, Path(a.out)",
        ["tests/test_export_main.py"],
    ),
    (
        "export main__mutmut_30: the store not passed",
        "server/routers/export.py",
        "SimpleNamespace(store=store, records=StudyRecords(store)), a.study_id, Path(a.out)",
        "SimpleNamespace(records=StudyRecords(store)), a.study_id, Path(a.out)",
        ["tests/test_export_main.py"],
    ),
    (
        "export _empty_dataset__mutmut_35: the empty states given one step",
        "server/routers/export.py",
        "\n        states=np.zeros((0, 0, sd), np.float32),",
        "\n        states=np.zeros((0, 1, sd), np.float32),",
        ["tests/test_export_empty_study.py"],
    ),
    (
        "export _empty_dataset__mutmut_40: the empty next_states given one episode",
        "server/routers/export.py",
        "next_states=np.zeros((0, 0, sd), np.float32),",
        "next_states=np.zeros((1, 0, sd), np.float32),",
        ["tests/test_export_empty_study.py"],
    ),
    (
        "export _empty_dataset__mutmut_45: the empty commands float64",
        "server/routers/export.py",
        "commands=np.zeros((0, 0, FEATURE_DIM), np.float32),",
        "commands=np.zeros((0, 0, FEATURE_DIM), ),",
        ["tests/test_export_empty_study.py"],
    ),
    (
        "export _empty_dataset__mutmut_55: the empty rewards float64",
        "server/routers/export.py",
        "rewards=np.zeros((0, 0), np.float32),",
        "rewards=np.zeros((0, 0), None),",
        ["tests/test_export_empty_study.py"],
    ),
    (
        "orbit encoder_loss__mutmut_50: the VIB over every step, padding included",
        "interface/orbit/pretrain.py",
        "    vib = L.vib_loss(mu, std, valid)\n    loss = rpe + cfg.beta1 * vib",
        "    vib = L.vib_loss(mu, std, None)\n    loss = rpe + cfg.beta1 * vib",
        ["tests/test_wiring_encoder_vib.py"],
    ),
]
"""Survivors of the runs in results/mutation/ that a test written after the run kills."""


def check_issue_mutants(
    source: Path,
    work: Path,
    out: Path,
    mutants: list[tuple[str, str, str, str, list[str]]] | None = None,
    report_name: str = "issue_mutants.txt",
) -> None:
    """Apply each mutant (default: ISSUE_MUTANTS) in a scratch copy, run its tests, revert it."""
    copy_tree(work, source)
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(work))
    lines, missed = [], []
    for what, rel, old, new, tests in ISSUE_MUTANTS if mutants is None else mutants:
        path = work / rel
        original = path.read_text()
        if original.count(old) != 1:
            raise SystemExit(f"{what}: {old!r} occurs {original.count(old)} times in {rel}")
        path.write_text(original.replace(old, new))
        try:
            res = subprocess.run(
                [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *tests],
                cwd=work,
                env=env,
                capture_output=True,
                text=True,
            )
        finally:
            path.write_text(original)
        failed = [
            ln.split(" ", 1)[1].split(" - ")[0]
            for ln in res.stdout.splitlines()
            if ln.startswith(("FAILED", "ERROR"))
        ]
        verdict = (
            "caught" if res.returncode == 1 and failed else f"NOT caught (rc {res.returncode})"
        )
        if not failed:
            missed.append(what)
        lines.append(f"- {what} ({rel}): {verdict} by")
        lines += [f"    {f}" for f in failed]
        print("\n".join(lines[-len(failed) - 1 :]), flush=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / report_name).write_text("\n".join(lines) + "\n")
    if missed:
        raise SystemExit(f"mutants not caught: {missed}")


def copy_tree(dst: Path, source: Path) -> None:
    """`source`'s tracked and untracked-but-not-ignored files, copied to dst."""
    if dst.exists():
        shutil.rmtree(dst)
    files = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=source,
        check=True,
        capture_output=True,
    ).stdout.split(b"\0")
    for raw in files:
        if not raw:
            continue
        rel = raw.decode()
        src = source / rel
        if not src.is_file() or rel.startswith(("results/", "docs/", "benchmarks/")):
            continue
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst / rel)


def dirty(source: Path) -> bool:
    """Whether `source` has changes to tracked files (the copy holds them, the commit does not)."""
    return bool(
        subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=source,
            capture_output=True,
            text=True,
        ).stdout.strip()
    )


def toml_list(items: list[str]) -> str:
    return "[" + ", ".join(json.dumps(i) for i in items) + "]"


def test_args(group: Group, with_new: bool) -> list[str]:
    args: list[str] = []
    for t in group.tests:
        args.append(t)
    if "tests/test_orbit_training.py" in group.tests:
        args += ["-k", f"not test_orbit_training or ({ORBIT_TRAINING_FAST})"]
    if with_new:
        args += [t for t in group.new_tests if (ROOT / t).is_file()]
    return args


def run_group(
    name: str,
    group: Group,
    work: Path,
    out: Path,
    with_new: bool,
    children: int,
    source: Path,
    sample: int | None = None,
    report_only: bool = False,
) -> dict:
    tests = test_args(group, with_new)
    if not [t for t in tests if t.startswith("tests/")]:
        raise SystemExit(f"group {name}: no test file selected (new tests missing?)")
    globs = sampled(group.mutants, sample or group.sample)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)
    mutmut = [sys.executable, "-m", "mutmut"]
    if report_only:  # an interrupted run: report what its scratch copy holds
        return report(name, group, work, out, tests, globs, sample, None, env)
    copy_tree(work, source)
    # mutmut reads [tool.mutmut] from pyproject.toml in its working directory
    pyproject = work / "pyproject.toml"
    pyproject.write_text(
        pyproject.read_text()
        + "\n[tool.mutmut]\n"
        + 'source_paths = ["interface", "server", "gaze", "studies", "web"]\n'
        + f"only_mutate = {toml_list(group.files)}\n"
        + f"pytest_add_cli_args_test_selection = {toml_list(tests)}\n"
        + 'pytest_add_cli_args = ["-p", "no:cacheprovider", "-q"]\n'
        + 'process_isolation = "forkserver"\n'
        + 'disable_mutation_types = ["string"]\n'
        + f"do_not_mutate_patterns = {toml_list(LOGGING_LINES)}\n"
        + "timeout_multiplier = 5.0\n"
        + "timeout_constant = 20.0\n"
    )
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=source, capture_output=True, text=True
    ).stdout.strip()
    run_info = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "source": f"{source} at {commit}" + (" (uncommitted changes)" if dirty(source) else ""),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "loadavg_1_5_15_at_start": [round(x, 2) for x in os.getloadavg()],
    }
    (work / "mutation-run.json").write_text(json.dumps(run_info, indent=2) + "\n")
    t0 = time.time()
    cmd = [*mutmut, "run", "--max-children", str(children), *globs]
    print(f"[{name}] {' '.join(cmd)}\n[{name}] tests: {' '.join(tests)}", flush=True)
    subprocess.run(cmd, cwd=work, env=env, check=False)
    wall = time.time() - t0
    return report(name, group, work, out, tests, globs, sample, wall, env)


def report(
    name: str,
    group: Group,
    work: Path,
    out: Path,
    tests: list[str],
    globs: list[str],
    sample: int | None,
    wall: float | None,
    env: dict[str, str],
) -> dict:
    """stats.json, results.txt and survivors.txt from mutmut's state in `work`."""
    mutmut = [sys.executable, "-m", "mutmut"]
    subprocess.run([*mutmut, "export-cicd-stats"], cwd=work, env=env, check=True)
    stats = json.loads((work / "mutants" / "mutmut-cicd-stats.json").read_text())
    res = subprocess.run(
        [*mutmut, "results", "--all", "true"], cwd=work, env=env, capture_output=True, text=True
    ).stdout
    wanted = [ln.strip() for ln in res.splitlines() if ln.strip()]
    if globs:  # only the mutants run (the functions in scope, the sample)
        import fnmatch

        wanted = [ln for ln in wanted if any(fnmatch.fnmatch(ln.split(":")[0], g) for g in globs)]
    counts: dict[str, int] = {}
    for ln in wanted:
        status = ln.rsplit(":", 1)[1].strip()
        counts[status] = counts.get(status, 0) + 1
    killed = counts.get("killed", 0) + counts.get("timeout", 0)
    bad = counts.get("survived", 0) + counts.get("no tests", 0)
    info = work / "mutation-run.json"
    summary = {
        **(json.loads(info.read_text()) if info.is_file() else {}),
        "ended_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "loadavg_1_5_15_at_end": [round(x, 2) for x in os.getloadavg()],
        "group": name,
        "files": group.files,
        "mutants": globs,
        "sample": f"every mutant numbered a multiple of {sample or group.sample}",
        "tests": tests,
        "counts": counts,
        "score": round(100.0 * killed / max(killed + bad, 1), 1),
        "mutmut_cicd_stats": stats,
        "wall_s": None if wall is None else round(wall, 1),
        "complete": not counts.get("not checked", 0),
        "mutmut": subprocess.run(
            [sys.executable, "-m", "pip", "show", "mutmut"], capture_output=True, text=True
        ).stdout.split("\n")[1],
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "stats.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "results.txt").write_text("\n".join(wanted) + "\n")
    surv = []
    for ln in wanted:
        key, status = (s.strip() for s in ln.rsplit(":", 1))
        if status in ("survived", "no tests"):
            diff = subprocess.run(
                [*mutmut, "show", key], cwd=work, env=env, capture_output=True, text=True
            ).stdout
            surv.append(diff)
    (out / "survivors.txt").write_text("\n".join(surv))
    print(json.dumps(summary, indent=2), flush=True)
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("groups", nargs="*", default=list(GROUPS))
    ap.add_argument("--list", action="store_true")
    ap.add_argument(
        "--issue-mutants",
        action="store_true",
        help="apply each mutation of issue 19 by hand and show the tests that catch it",
    )
    ap.add_argument(
        "--killed-survivors",
        action="store_true",
        help="apply each survivor of a run that a later test kills, by hand, as --issue-mutants",
    )
    ap.add_argument("--without-new-tests", action="store_true", help="the 'before' baseline")
    ap.add_argument("--work", type=Path, default=Path("/tmp/orbit-mutation"))
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "mutation")
    ap.add_argument("--children", type=int, default=1, help="mutants run at once")
    ap.add_argument(
        "--report-only",
        action="store_true",
        help="write the report of an interrupted run from its scratch copy (--work); runs nothing",
    )
    ap.add_argument(
        "--sample", type=int, help="1 (every mutant), 2, 5, 10, 20 or 50; default per group"
    )
    ap.add_argument(
        "--source",
        type=Path,
        default=ROOT,
        help="checkout to copy (e.g. a worktree of an older commit, for a before/after score)",
    )
    args = ap.parse_args()
    for g in args.groups:
        if g not in GROUPS:
            raise SystemExit(f"unknown group {g!r}; expected some of {list(GROUPS)}")
    if args.issue_mutants:
        check_issue_mutants(args.source, args.work / "issue", args.out)
        return
    if args.killed_survivors:
        check_issue_mutants(
            args.source,
            args.work / "survivors",
            args.out,
            KILLED_SURVIVORS,
            "killed_survivors.txt",
        )
        return
    if args.list:
        for g in args.groups:
            grp = GROUPS[g]
            print(f"{g}: mutates {grp.files} {grp.mutants or ''}")
            print(f"    tests: {' '.join(test_args(grp, not args.without_new_tests))}")
        return
    for g in args.groups:
        run_group(
            g,
            GROUPS[g],
            args.work / g,
            args.out / g,
            with_new=not args.without_new_tests,
            children=args.children,
            source=args.source,
            sample=args.sample,
            report_only=args.report_only,
        )


if __name__ == "__main__":
    main()
