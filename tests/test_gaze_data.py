"""The recorded gaze features ship inside the package; participants are found from folders."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import interface
from interface.users import (
    PACKAGE_GAZE_ROOT,
    GazeDataMissing,
    RecordedGazeUser,
    list_participants,
)
from interface.users.recorded import load_participant

REPO = Path(__file__).resolve().parents[1]


def test_the_package_ships_all_x2t_participants_with_their_licence():
    assert PACKAGE_GAZE_ROOT.is_relative_to(Path(interface.__file__).parent)
    for session in ("default", "offline"):
        assert list_participants(PACKAGE_GAZE_ROOT, session) == list(range(8))
    assert "MIT License" in (PACKAGE_GAZE_ROOT / "LICENSE").read_text()
    assert "X2T" in (PACKAGE_GAZE_ROOT / "README.md").read_text()


def _default_root(env: dict[str, str]) -> str:
    code = "from interface.users import DEFAULT_GAZE_ROOT; print(DEFAULT_GAZE_ROOT)"
    out = subprocess.run(
        [sys.executable, "-c", code],
        env={**env, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout.strip()


def test_orbit_gaze_data_overrides_the_shipped_folder(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "ORBIT_GAZE_DATA"}
    assert Path(_default_root(env)) == PACKAGE_GAZE_ROOT
    assert Path(_default_root({**env, "ORBIT_GAZE_DATA": str(tmp_path)})) == tmp_path


def _copy_participant(src: int, root: Path, session: str, name: str) -> None:
    shutil.copytree(PACKAGE_GAZE_ROOT / session / str(src), root / session / name)


def test_a_labs_own_recordings_in_the_same_layout_are_discovered(tmp_path):
    _copy_participant(3, tmp_path, "default", "11")
    _copy_participant(4, tmp_path, "default", "2")
    (tmp_path / "default" / "notes").mkdir()  # not a participant id
    half = tmp_path / "default" / "5"  # no calibration file: not a usable participant
    half.mkdir()
    shutil.copy(PACKAGE_GAZE_ROOT / "default" / "5" / "data.hdf5", half)
    assert list_participants(tmp_path, "default") == [2, 11]
    assert list_participants(tmp_path, "offline") == []

    user = RecordedGazeUser("nav", 11, root=tmp_path)
    original = load_participant(PACKAGE_GAZE_ROOT, 3, "default")
    assert np.array_equal(user.recording.groups, original["obses"])
    with pytest.raises(ValueError, match=r"one of \[2, 11\]"):
        RecordedGazeUser("nav", 5, root=tmp_path)
    with pytest.raises(GazeDataMissing, match="ORBIT_GAZE_DATA"):
        RecordedGazeUser("nav", 2, root=tmp_path, session="offline")
