"""Study protocols: declarative files (TOML or JSON) loaded and validated here.

A protocol says what a participant goes through, in order: calibrate, run phases
of episodes with an interface, answer a survey after each phase. The server
turns a protocol into a flat *plan* of blocks (`Protocol.plan(order)`), and the
live session walks that plan; progress through it is derived from the rows in
the store, so a reconnecting participant resumes where they stopped.

Two protocols ship in studies/protocols/:

- `offline_collection`: the expert runs sessions of 100 episodes with the
  directional interface, with a fresh calibration at the start of each session
  (paper: 12 sessions x 100 episodes, Sec. "User study" / appendix).
- `user_study`: phase A directional (100 episodes), phase B ORBIT pretrained on
  the offline data and fine-tuned online (200 episodes), the order of A and B
  counterbalanced across participants.

Validation errors name the file and the field (`ProtocolError`).
"""

from __future__ import annotations

import itertools
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tomllib
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from interface.domains.base import MAX_STEPS

PROTOCOL_DIR = Path(__file__).resolve().parent / "protocols"
"""Where the shipped protocol files live."""

NAME_PATTERN = r"^[a-z0-9_]{1,64}$"
"""A protocol's registry name (its file stem). The server's API takes names like this or
whole documents, never paths (`load_protocol_by_name`)."""
MAX_PHASES = 8
"""At most 8 phases: 8! = 40 320 counterbalanced orders (order i is computed directly)."""
MAX_TOTAL_EPISODES = 100_000
"""Sessions x episodes over all phases (the paper's offline collection is 1 200)."""

SCHEMA_VERSION = 1
"""Version of the protocol file format this loader reads."""

Direction = Literal["left", "right", "top", "bottom"]

# Table III of the paper (7-point Likert items, 1 = strongly disagree, 7 = strongly agree).
PAPER_LIKERT_ITEMS: tuple[str, ...] = (
    "The system performed the task I wanted",
    "I felt in control",
    "The system responded to my input in the way that I expected",
    "The system was competent at performing tasks, even if they weren't the tasks I wanted",
    "The system improved over time",
    "I improved at using the system over time",
    "I always looked directly at my final target, holding the same gaze throughout an episode",
    "I compensated for flaws in the system by changing my gaze over time, "
    "e.g., by exaggerating looking in certain directions",
)
PAPER_FREE_TEXT = "Please describe your command strategy"


class ProtocolError(ValueError):
    """A protocol file that cannot be used; the message says which file and field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CalibrationSpec(_Strict):
    """How the directional interface is calibrated (paper: 4 targets x 20 webcam images)."""

    directions: tuple[Direction, ...] = ("left", "right", "top", "bottom")
    """Targets shown one by one, in this order."""
    frames_per_target: int = Field(20, ge=1, le=500)
    """Face frames (with features) recorded per target."""
    settle_s: float = Field(1.0, ge=0.0, le=10.0)
    """Seconds after a target appears before frames count (time to move the eyes)."""
    validation: tuple[Direction, ...] = ()
    """Validation targets shown after the calibration targets (as jsPsych/WebGazer studies do):
    their frames are decoded by the freshly fitted estimator, never fitted on, and the share
    decoded to the right direction is the calibration's accuracy (stored with it)."""
    validation_frames: int | None = Field(None, ge=1, le=500)
    """Frames per validation target (default: frames_per_target)."""
    min_accuracy: float | None = Field(None, ge=0.0, le=1.0)
    """Below this validation accuracy the calibration is stored as rejected and the participant
    is asked to calibrate again (None: any accuracy is accepted)."""
    stall_timeout_s: float = Field(30.0, ge=1.0, le=600.0)
    """The participant page cancels a calibration in which no frame counted for this long
    (no camera, no face) and says why, instead of waiting forever."""

    @field_validator("directions")
    @classmethod
    def _distinct(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        if len(set(v)) != len(v) or len(v) < 2:
            raise ValueError("directions must be at least 2 distinct targets")
        return v

    @model_validator(mode="after")
    def _threshold_needs_validation(self) -> CalibrationSpec:
        if self.min_accuracy is not None and not self.validation:
            raise ValueError("min_accuracy needs validation targets (calibration.validation)")
        return self


class RewardSpec(_Strict):
    """Where the binary success label comes from."""

    mode: Literal["auto", "key"] = "auto"
    """auto: goal reached (the paper automates it); key: the participant presses `key` on
    success."""
    key: str = " "
    """Key (KeyboardEvent.key) the participant presses in `key` mode."""


SURVEY_ITEM_LENGTH = 128
"""Characters of a survey item kept in the store (the width of `survey_responses.item`, which
tests/test_constants.py checks): the live server and the simulated study cut items to it,
the analysis matches the protocol's items cut the same way."""


class SurveySpec(_Strict):
    """The questionnaire after a phase (paper Table III plus the free-text prompt)."""

    likert: tuple[str, ...] = PAPER_LIKERT_ITEMS
    """7-point Likert statements."""
    scale: int = Field(7, ge=3, le=11)
    """Points on the scale (1 = strongly disagree ... scale = strongly agree)."""
    free_text: tuple[str, ...] = (PAPER_FREE_TEXT,)
    """Open questions."""

    def answers(
        self, likert: Sequence[int], text: Sequence[str]
    ) -> list[tuple[str, float | None, str | None]]:
        """One participant's answers as store rows, (item, value, text) in the order of the
        items, each item cut to SURVEY_ITEM_LENGTH; ValueError when they do not fit."""
        if len(likert) != len(self.likert):
            raise ValueError(f"expected {len(self.likert)} Likert answers, got {len(likert)}")
        if any(not 1 <= v <= self.scale for v in likert):
            raise ValueError(f"Likert answers must be 1..{self.scale}")
        if len(text) != len(self.free_text):
            raise ValueError(f"expected {len(self.free_text)} text answers, got {len(text)}")
        return [
            (item[:SURVEY_ITEM_LENGTH], float(value), None)
            for item, value in zip(self.likert, likert, strict=True)
        ] + [
            (item[:SURVEY_ITEM_LENGTH], None, answer)
            for item, answer in zip(self.free_text, text, strict=True)
        ]


class PhaseSpec(_Strict):
    """One phase: a number of episodes with one interface."""

    id: str = Field(pattern=r"^[A-Za-z0-9_-]{1,32}$")
    """Short id used in the store and in counterbalancing (e.g. "A")."""
    title: str = ""
    """Shown to the participant."""
    interface: Literal["directional", "orbit"]
    """directional: the calibrated default interface; orbit: the pretrained ORBIT policy."""
    episodes: int = Field(ge=1, le=100_000)
    """Episodes per session of this phase."""
    sessions: int = Field(1, ge=1, le=1000)
    """Sessions (blocks) of `episodes` each; each is one store session."""
    calibrate: Literal["each_session", "if_missing", "never"] = "if_missing"
    """each_session: fresh calibration before every session; if_missing: reuse the participant's
    latest calibration, calibrating only when there is none."""
    finetune: bool = False
    """Fine-tune ORBIT between episodes (Alg. 1, n = m = 20); orbit phases only."""
    survey: bool = True
    """Ask the survey when the phase's last session ends."""
    instructions: str = ""
    """How this interface works (the paper informs users before each phase)."""

    @model_validator(mode="after")
    def _finetune_needs_orbit(self) -> PhaseSpec:
        if self.finetune and self.interface != "orbit":
            raise ValueError(f"phase {self.id!r}: finetune = true needs interface = 'orbit'")
        return self


class Protocol(_Strict):
    """A whole study protocol."""

    schema_version: int = SCHEMA_VERSION
    """File format version (this loader reads 1)."""
    name: str = Field(pattern=NAME_PATTERN)
    """Registry name (the file stem)."""
    title: str = ""
    description: str = ""
    domain: Literal["nav"] = "nav"
    """The live server renders the four-rooms navigation task (the paper's user study)."""
    seed: int = 0
    """Base seed: goals/start states of episode k of a block come from (seed, participant, block,
    k)."""
    max_steps: int = Field(MAX_STEPS, ge=1, le=10_000)
    """Episode cut-off (paper: 200)."""
    calibration: CalibrationSpec = CalibrationSpec()
    rewards: RewardSpec = RewardSpec()
    survey: SurveySpec = SurveySpec()
    phases: tuple[PhaseSpec, ...] = Field(min_length=1, max_length=MAX_PHASES)
    calibrate_at_start: bool = True
    """Calibrate before the first block whatever its interface (paper: "once at the start of each
    study"); the features also give the participant's calibration mean for Fig. 4c."""
    counterbalance: bool = False
    """Permute the phase order across participants (participant i gets permutation i mod n!)."""
    offline_study: str | None = None
    """Name of the study whose episodes are the offline data for ORBIT fine-tuning (50/50
    batches)."""
    record_frames: bool = False
    """Keep every session's raw webcam JPEG frames and their arrival times (server/recording,
    docs/recording.md) so it can be replayed. Frames are personal data: off by default (the
    store keeps only the 128-D features)."""

    @field_validator("schema_version")
    @classmethod
    def _known_version(cls, v: int) -> int:
        if v != SCHEMA_VERSION:
            raise ValueError(
                f"schema_version {v} is not supported (this server reads {SCHEMA_VERSION})"
            )
        return v

    @model_validator(mode="after")
    def _unique_phase_ids(self) -> Protocol:
        ids = [p.id for p in self.phases]
        if len(set(ids)) != len(ids):
            raise ValueError(f"phase ids must be unique, got {ids}")
        if self.total_episodes > MAX_TOTAL_EPISODES:
            raise ValueError(
                f"sessions x episodes over all phases is {self.total_episodes}, more than "
                f"{MAX_TOTAL_EPISODES}"
            )
        return self

    # ---- plan -------------------------------------------------------------------------
    def orders(self) -> list[tuple[str, ...]]:
        """All phase orders participants can be assigned (one when not counterbalanced)."""
        ids = tuple(p.id for p in self.phases)
        if not self.counterbalance:
            return [ids]
        return [tuple(o) for o in itertools.permutations(ids)]

    def order_for(self, participant_index: int) -> tuple[str, ...]:
        """Counterbalanced assignment: the i-th registered participant gets order i mod n!,
        the same order as `orders()[i % n!]`, decoded from i without listing the n! orders."""
        ids = [p.id for p in self.phases]
        if not self.counterbalance:
            return tuple(ids)
        k = participant_index % math.factorial(len(ids))
        out = []
        for i in range(len(ids), 0, -1):  # factorial number system: lexicographic rank k
            digit, k = divmod(k, math.factorial(i - 1))
            out.append(ids.pop(digit))
        return tuple(out)

    def phase(self, phase_id: str) -> PhaseSpec:
        for p in self.phases:
            if p.id == phase_id:
                return p
        raise KeyError(f"protocol {self.name!r} has no phase {phase_id!r}")

    def plan(self, order: tuple[str, ...] | list[str]) -> list[Block]:
        """The flat list of blocks a participant with this phase order goes through."""
        if sorted(order) != sorted(p.id for p in self.phases):
            raise ProtocolError(
                f"order {list(order)} is not a permutation of the phases of {self.name!r}"
            )
        blocks: list[Block] = []
        for phase_id in order:
            ph = self.phase(phase_id)
            for s in range(ph.sessions):
                blocks.append(
                    Block(
                        index=len(blocks),
                        phase=ph,
                        session_index=s,
                        needs_calibration=ph.calibrate == "each_session"
                        or (ph.calibrate == "if_missing" and ph.interface == "directional")
                        or (self.calibrate_at_start and not blocks),
                        fresh_calibration=ph.calibrate == "each_session",
                        survey_after=ph.survey and s == ph.sessions - 1,
                    )
                )
        return blocks

    @property
    def total_episodes(self) -> int:
        return sum(p.episodes * p.sessions for p in self.phases)


@dataclass(frozen=True)
class Block:
    """One store session's worth of the plan: `phase.episodes` episodes with one interface."""

    index: int
    """Position in the participant's plan."""
    phase: PhaseSpec
    session_index: int
    """Which of the phase's sessions this is (0-based)."""
    needs_calibration: bool
    """A calibration must exist before the episodes start."""
    fresh_calibration: bool
    """It must be one recorded for this block (not an earlier one)."""
    survey_after: bool
    """The phase survey follows this block."""


# ---- loading ---------------------------------------------------------------------------------
def _read(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ProtocolError(f"{path}: cannot read protocol file ({e.strerror})") from e
    try:
        if path.suffix == ".toml":
            return tomllib.loads(text)
        if path.suffix == ".json":
            return json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise ProtocolError(f"{path}: not valid {path.suffix[1:].upper()}: {e}") from e
    raise ProtocolError(f"{path}: protocol files must end in .toml or .json")


def _explain(source: str, err: ValidationError) -> ProtocolError:
    errors = err.errors()
    # A list whose only item is invalid also gets "should have at least 1 item" from pydantic
    # (the bad item is dropped before the length check): that follows from the item's own
    # error, so only the item's error is shown.
    errors = [
        e
        for e in errors
        if not (
            e["type"] == "too_short"
            and any(
                len(o["loc"]) > len(e["loc"]) and tuple(o["loc"][: len(e["loc"])]) == e["loc"]
                for o in errors
            )
        )
    ]
    lines = [f"{source}: invalid protocol ({len(errors)} problem(s))"]
    for e in errors:
        loc = ".".join(str(x) for x in e["loc"]) or "(top level)"
        lines.append(f"  - {loc}: {e['msg']}")
    return ProtocolError("\n".join(lines))


def parse_protocol(data: dict, source: str = "<protocol>") -> Protocol:
    """Validate a protocol given as a dict (e.g. posted by the experimenter page)."""
    if not isinstance(data, dict):
        raise ProtocolError(
            f"{source}: a protocol must be a table/object, got {type(data).__name__}"
        )
    try:
        return Protocol.model_validate(data)
    except ValidationError as e:
        raise _explain(source, e) from None


def parse_protocol_text(text: str, fmt: str = "toml", source: str = "<protocol>") -> Protocol:
    """Validate a protocol given as TOML or JSON text (pasted or uploaded on the experimenter
    page): the same errors as a file, with `source` in place of the path."""
    try:
        if fmt == "toml":
            data = tomllib.loads(text)
        elif fmt == "json":
            data = json.loads(text)
        else:
            raise ProtocolError(f"{source}: format must be 'toml' or 'json', got {fmt!r}")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise ProtocolError(f"{source}: not valid {fmt.upper()}: {e}") from e
    return parse_protocol(data, source=source)


def _require_name(name: str) -> None:
    if not isinstance(name, str) or not re.fullmatch(NAME_PATTERN, name):
        raise ProtocolError(
            f"protocol name {str(name)[:40]!r} is not a name (lower-case letters, digits, _; "
            "at most 64); post the whole protocol document instead of a path"
        )


def find_protocol(name: str, directories: list[Path]) -> Protocol:
    """Load a protocol by name from the first of `directories` that has it (the shipped folder
    first, then `orbit serve --protocols DIR` folders). A name only, never a path: a string
    that is not a name (a path, a name ending in .json/.toml) is refused."""
    _require_name(name)
    for d in directories:
        if name in available_protocols(d):
            return load_protocol(name, d)
    known = sorted({n for d in directories for n in available_protocols(d)})
    where = ", ".join(str(d) for d in directories)
    raise ProtocolError(
        f"no protocol named {name!r} in {where} (known: {', '.join(known) or 'none'})"
    )


def load_protocol(name_or_path: str | Path, directory: Path = PROTOCOL_DIR) -> Protocol:
    """Load a protocol by name (a file in `directory`) or by path, and validate it."""
    p = Path(name_or_path)
    if p.suffix not in (".toml", ".json"):
        candidates = [directory / f"{p.name}.toml", directory / f"{p.name}.json"]
        found = [c for c in candidates if c.exists()]
        if not found:
            known = ", ".join(available_protocols(directory)) or "none"
            raise ProtocolError(
                f"no protocol named {str(name_or_path)!r} in {directory} (known: {known})"
            )
        p = found[0]
    proto = parse_protocol(_read(p), source=str(p))
    if proto.name != p.stem:
        raise ProtocolError(f"{p}: name = {proto.name!r} must match the file name {p.stem!r}")
    return proto


def load_protocol_by_name(name: str, directory: Path = PROTOCOL_DIR) -> Protocol:
    """A protocol from `directory` by its registry name only: a string that is not a name
    (a path, a name ending in .json/.toml) is refused, so callers cannot read other files."""
    _require_name(name)
    return load_protocol(name, directory)


def available_protocols(directory: Path = PROTOCOL_DIR) -> list[str]:
    """Names of the protocol files in `directory`."""
    if not directory.is_dir():
        return []
    return sorted({f.stem for f in directory.iterdir() if f.suffix in (".toml", ".json")})
