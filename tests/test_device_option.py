"""`orbit pretrain/ablate --device auto|cpu|cuda`: the choice is checked before any work, and
the CPU run is the run it always was. (Tests stay on the CPU; a GPU run is timed by hand.)"""

from __future__ import annotations

import pytest
import torch
from typer.testing import CliRunner

from interface.orbit.pretrain import resolve_device
from server.cli import app


def test_auto_picks_cuda_only_where_torch_sees_one():
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu") == "cpu"
    with pytest.raises(ValueError, match="auto, cpu or cuda"):
        resolve_device("tpu")
    assert resolve_device("cuda", here=False) == "cuda"  # a Ray sweep's tasks may have one
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="sees no CUDA device"):
            resolve_device("cuda")


@pytest.mark.parametrize("command", ["pretrain", "ablate"])
def test_cli_refuses_a_bad_device_before_any_work(command, tmp_path):
    args = [command, "--device", "tpu", "--out", str(tmp_path / "x")]
    if command == "pretrain":
        args += ["--db", str(tmp_path / "missing.db")]  # never opened: the device fails first
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2
    assert "device must be auto, cpu or cuda" in res.output
    assert not (tmp_path / "x").exists()


def test_pretrain_on_cpu_is_the_default_run(tiny_nav_dataset):
    """device="cpu" (and "auto" on a machine without a GPU) trains exactly the default run,
    and the agent comes back on the CPU."""
    from interface.orbit import make_config, pretrain

    cfg = make_config("nav", "orbit", "tiny")
    torch.set_num_threads(1)
    a = pretrain(tiny_nav_dataset, cfg, seed=0, progress=False)
    b = pretrain(tiny_nav_dataset, cfg, seed=0, progress=False, device="cpu")
    assert b.meta["device"] == "cpu"
    assert all(p.device.type == "cpu" for p in b.parameters())
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(x, y), name


@pytest.fixture(scope="module")
def tiny_nav_dataset():
    from interface.orbit.experiments import collect_offline, make_user

    return collect_offline("nav", [make_user("nav", "scripted")], 4, 3, 0)
