"""Make a recording from a scripted participant (real JPEG face frames, real wall clock).

Used to build the replay fixtures in tests/fixtures/ and by the tests themselves:

    python -m server.recording.scripted --out tests/fixtures/directional_2ep.orbitrec
"""

from __future__ import annotations

import argparse
import asyncio
import secrets
import shutil
import tempfile
from pathlib import Path
from typing import Any

from server.recording.client import (
    GazeActor,
    ParticipantClient,
    ScriptedParticipant,
    register_participant,
    ws_url,
)


def tiny_protocol(**over: Any) -> dict[str, Any]:
    """Calibration (4 targets x 5 frames) + 2 directional episodes of at most 30 steps + survey,
    with raw frames recorded."""
    proto: dict[str, Any] = {
        "name": "replay_fixture",
        "domain": "nav",
        "seed": 11,
        "max_steps": 30,
        "calibrate_at_start": True,
        "counterbalance": False,
        "record_frames": True,
        "calibration": {"frames_per_target": 5, "settle_s": 0.3},
        "survey": {"likert": ["I felt in control"], "free_text": ["Strategy?"]},
        "phases": [{"id": "A", "interface": "directional", "episodes": 2, "survey": True}],
    }
    proto.update(over)
    return proto


async def _drive(
    base_url: str,
    token: str,
    protocol: dict,
    fps: float,
    disconnect_at_step: int | None,
    away_every: int,
) -> dict[str, Any]:
    reg = await register_participant(base_url, token, "recorded", protocol, code="R01")
    url = ws_url(base_url, reg["secret"])
    actor = GazeActor()
    c = await ParticipantClient(url).connect()
    if disconnect_at_step is not None:
        # First connection: calibrate, start an episode, drop mid-episode.
        p = ScriptedParticipant(c, actor, fps=fps)
        stop = asyncio.Event()

        async def watch() -> None:
            await c.wait_for(
                lambda m: m.get("type") == "state" and m.get("t", 0) >= disconnect_at_step,
                timeout=120,
            )
            stop.set()

        w = asyncio.create_task(watch())
        await p.run(stop=stop)
        w.cancel()
        await c.abort()
        c = await ParticipantClient(url).connect()
    p = ScriptedParticipant(c, actor, fps=fps, away_every=away_every)
    stats = await p.run()
    await c.flush()
    await c.close()
    return {"episodes": stats.episodes, "frames": stats.frames}


def record_scripted_session(
    out: Path,
    protocol: dict | None = None,
    fps: float = 15.0,
    disconnect_at_step: int | None = None,
    away_every: int = 0,
    control_hz: float = 8.0,
    ckpt: Path | None = None,
) -> dict[str, Any]:
    """Run a wall-clock server with frame recording on, drive one scripted participant through
    `protocol`, and move the recording to `out`."""
    from server.recording.serving import ServerThread
    from server.settings import Settings

    protocol = protocol or tiny_protocol()
    with tempfile.TemporaryDirectory(prefix="orbit-rec-") as tmp:
        root = Path(tmp)
        token = secrets.token_urlsafe(18)
        settings = Settings(
            db_url=f"sqlite:///{root / 'live.db'}",
            token=token,
            port=0,
            runs_dir=root / "runs",
            control_hz=control_hz,
            recordings_dir=root / "rec",
            inter_episode_s=0.0,
            ckpt=ckpt,
        )
        with ServerThread(settings) as srv:
            summary = asyncio.run(
                _drive(srv.base_url, token, protocol, fps, disconnect_at_step, away_every)
            )
        files = sorted((root / "rec").rglob("*.orbitrec"))
        if len(files) != 1:
            raise RuntimeError(f"expected one recording, found {files}")
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(files[0], out)
    return {**summary, "path": str(out), "bytes": out.stat().st_size}


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--disconnect-at-step", type=int, default=None)
    ap.add_argument("--away-every", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=2)
    a = ap.parse_args()
    proto = tiny_protocol()
    proto["phases"][0]["episodes"] = a.episodes
    info = record_scripted_session(a.out, proto, a.fps, a.disconnect_at_step, a.away_every)
    print(
        f"wrote {info['path']} ({info['bytes']} bytes, {info['frames']} frames, "
        f"{len(info['episodes'])} episode ends)"
    )


if __name__ == "__main__":
    main()
