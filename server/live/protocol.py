"""The participant WebSocket message protocol (version 1).

One WebSocket per participant link: ``/ws/participant/{secret}``. The secret
identifies the participant and reaches only their own session.

Browser -> server
-----------------
* **binary message**: one webcam frame as JPEG bytes. The page keeps ONE frame in
  flight: it sends the next frame only after the ``frame_ack`` of the previous one.
  A frame that arrives while the previous one is still being featurised is
  dropped (not queued) and acknowledged with ``status = "dropped"``.
* **text message**: a JSON object with a ``type``:

  ============== ==================================================================
  ``hello``       ``{"type": "hello", "v": 1}``; optional, the server greets anyway
  ``calibrate``   start (or redo) a calibration: ``{"type": "calibrate"}``
  ``cancel``      stop the running calibration, storing nothing: ``{"type": "cancel"}``
  ``start``       start the next episode: ``{"type": "start"}``
  ``reward``      user-given success in ``rewards.mode = "key"``: ``{"type": "reward"}``
  ``survey``      ``{"type": "survey", "phase": "A", "likert": [1..7, ...], "text": ["..."]}``
  ``ping``        ``{"type": "ping", "t": <client ms>}`` -> ``pong`` with the same ``t``
  ``clock``       replay only (``control_clock = "client"``): ``{"type": "clock", "t", "done"}``
  ``tick``        replay only: ``{"type": "tick", "t"}`` runs one control tick
  ============== ==================================================================

Server -> browser (JSON text, every message has ``"v": 1`` and a ``type``)
-------------------------------------------------------------------------
* ``welcome``: participant code, study, protocol summary, plan, control rate.
* ``progress``: where the participant is: ``stage`` is one of ``calibrate`` (a
  calibration is needed; send ``calibrate``), ``ready`` (send ``start`` for the next
  episode), ``episode`` (running), ``survey`` (answer the phase survey, the
  questions are included), ``done``; plus block, phase, episode counts, successes, and
  ``blocked: true`` (only then present: ready, but the next episode cannot start until the
  experimenter acts, e.g. no ORBIT policy yet; ``hello`` asks again).
* ``frame_ack``: ``{"seq", "status": ok|no_face|invalid_frame|dropped, "reason", "ms"}``.
* ``calibration_target``: ``{"direction", "position": [x, y] in [-1, 1] screen units
  (x right, y up), "index", "of", "frames"}``; frames count after ``settle_s``.
* ``calibration_progress``: ``{"direction", "collected", "needed"}``.
  Validation targets (``calibration.validation``) follow with ``"validation": true`` and
  their own ``index``/``of``; their frames are decoded, not fitted on.
* ``calibration_done``: ``{"calibration_id", "n_samples", "train_accuracy"}``, plus
  ``"validation_accuracy", "min_accuracy", "accepted"`` when the protocol validates; a
  calibration that is not accepted is stored as rejected and the stage stays ``calibrate``.
* ``calibration_cancelled``: the calibration was cancelled (nothing stored).
* ``episode_start``: ``{"episode", "of", "scene"}`` (the full static scene: walls, goal, agent).
* ``state``: ``{"t", "agent": [x, y], "action"}`` once per control tick while running.
* ``paused``: ``{"reason"}`` when no usable features arrive (face lost); the agent waits.
* ``episode_end``: ``{"episode", "success", "steps", "successes", "status"}``.
* ``policy``: ``{"version", "updates"}`` when a fine-tuned ORBIT policy was swapped in.
* ``error``: ``{"code", "message"}``: a malformed or out-of-place message. The
  session never closes because of a bad message; it says what was wrong.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

PROTOCOL_VERSION = 1
"""Bumped when a message changes shape; sent in every server message as ``v``."""


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid")
    v: int = PROTOCOL_VERSION


MAX_ECHO = 40
"""Characters of client input quoted back in an error (bad input is never echoed whole)."""


def short(value: Any, limit: int = MAX_ECHO) -> str:
    """repr(value), cut to `limit` characters: error replies name bad input, never copy it."""
    r = repr(value)
    return r if len(r) <= limit else r[: limit - 3] + "..."


class Hello(_Msg):
    type: Literal["hello"]
    client: str = Field("", max_length=200)


class Calibrate(_Msg):
    type: Literal["calibrate"]


class Cancel(_Msg):
    type: Literal["cancel"]


class Start(_Msg):
    type: Literal["start"]


class Reward(_Msg):
    type: Literal["reward"]


class Survey(_Msg):
    type: Literal["survey"]
    phase: str = Field(max_length=32)
    likert: list[Annotated[int, Field(ge=1, le=11)]] = Field(max_length=64)
    text: list[Annotated[str, Field(max_length=10_000)]] = Field([], max_length=16)


class Ping(_Msg):
    type: Literal["ping"]
    t: float = Field(0.0, allow_inf_nan=False)
    """Echoed in the pong: NaN there would make the reply invalid JSON."""


class Clock(_Msg):
    """Replay only (server started with control_clock = "client"): set the session time (s);
    ``done`` is when the next frame's processing ends (server/recording/clock.py)."""

    type: Literal["clock"]
    t: float = Field(allow_inf_nan=False)
    done: float | None = Field(None, allow_inf_nan=False)


class Tick(_Msg):
    """Replay only (control_clock = "client"): run one control tick at time ``t``."""

    type: Literal["tick"]
    t: float = Field(allow_inf_nan=False)


ClientMessage = Annotated[
    Hello | Calibrate | Cancel | Start | Reward | Survey | Ping | Clock | Tick,
    Field(discriminator="type"),
]
_client_adapter: TypeAdapter = TypeAdapter(ClientMessage)


class BadMessage(ValueError):
    """A client message that cannot be used; `code` is sent back in the ``error`` message."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


MAX_TEXT_CHARS = 64 * 1024
"""Longest text message parsed (Settings.max_text_bytes checks the bytes first)."""


def _no_constants(name: str) -> Any:
    raise BadMessage("bad_json", f"{name} is not a JSON number")


def parse_client_message(
    text: str,
) -> Hello | Calibrate | Cancel | Start | Reward | Survey | Ping | Clock | Tick:
    """Parse one JSON text message from the browser, or raise BadMessage saying why."""
    if len(text) > MAX_TEXT_CHARS:
        raise BadMessage(
            "too_large", f"text message of {len(text)} characters exceeds {MAX_TEXT_CHARS}"
        )
    try:
        raw = json.loads(text, parse_constant=_no_constants)
    except json.JSONDecodeError as e:
        raise BadMessage("bad_json", f"message is not JSON: {e.msg} at position {e.pos}") from None
    except RecursionError:  # e.g. "[[[[..." 50k deep: json's C scanner recurses (found by fuzzing)
        raise BadMessage(
            "bad_json", "message is nested too deeply to be a protocol message"
        ) from None
    if not isinstance(raw, dict):
        raise BadMessage("bad_message", "message must be a JSON object with a 'type'")
    if "v" in raw and raw["v"] != PROTOCOL_VERSION:
        raise BadMessage(
            "bad_version",
            f"protocol version {short(raw['v'])} not supported (server speaks {PROTOCOL_VERSION})",
        )
    kind = raw.get("type")
    known = ("hello", "calibrate", "cancel", "start", "reward", "survey", "ping", "clock", "tick")
    if kind not in known:
        raise BadMessage(
            "unknown_type",
            f"unknown message type {short(kind)}; expected one of {', '.join(known)}",
        )
    try:
        return _client_adapter.validate_python(raw)
    except ValidationError as e:
        # Field names come from the client (extra keys): cut each, and name at most 5 problems.
        errs = e.errors(include_input=False, include_url=False)
        problems = "; ".join(
            f"{'.'.join(str(x)[:MAX_ECHO] for x in err['loc'][1:]) or 'message'}: "
            f"{str(err['msg'])[:200]}"
            for err in errs[:5]
        )
        more = f" (and {len(errs) - 5} more)" if len(errs) > 5 else ""
        raise BadMessage("bad_fields", f"{kind}: {problems}{more}") from None


def server_message(kind: str, **fields: Any) -> dict[str, Any]:
    """A server -> browser message (JSON-able dict) with the version and type set."""
    return {"v": PROTOCOL_VERSION, "type": kind, **fields}
