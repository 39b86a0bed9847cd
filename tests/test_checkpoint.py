"""Checkpoints round-trip, are written atomically and refuse what is not theirs."""

from __future__ import annotations

import pytest
import torch
from model_support import tiny_net

from grasp_demo.checkpoint import (
    CheckpointError,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)


@pytest.mark.parametrize("kw", [dict(pool="mean", seed_mode="state"),
                                dict(fovea=16, context_size=16)])
def test_round_trip(tmp_path, kw):
    net = tiny_net(1, **kw).eval()
    path = save_checkpoint(tmp_path / "a" / "w.pt", net, metrics={"val": {"valid_rate": 0.5}},
                           data_recipe={"source": "generate", "seed": 3})
    ck = load_checkpoint(path)
    assert ck.config == net.config and ck.vocab == net.config.vocab
    assert ck.metrics["val"]["valid_rate"] == 0.5 and ck.data_recipe["seed"] == 3
    assert ck.preprocessing["image_size"] == 32 and not ck.model.training
    x, m = torch.rand(2, 3, 1, 32, 32), torch.ones(2, 3, dtype=torch.bool)
    with torch.no_grad():
        assert torch.equal(net.encode(x, m), ck.model.encode(x, m))
    assert [p.name for p in path.parent.iterdir()] == ["w.pt"]


def test_the_cpus_instruction_set_is_recorded(tmp_path, monkeypatch):
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    for cap in ("MKL_ENABLE_INSTRUCTIONS", "ATEN_CPU_CAPABILITY"):
        monkeypatch.delenv(cap, raising=False)
    cpu = read_checkpoint(save_checkpoint(tmp_path / "w.pt", tiny_net(1)))["cpu"]
    assert cpu == {"capability": torch.backends.cpu.get_cpu_capability(),
                   "ONEDNN_MAX_CPU_ISA": "AVX2"}
    assert cpu["capability"] in ("DEFAULT", "AVX2", "AVX512", "ZVECTOR", "VSX", "SVE256")


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    path = save_checkpoint(tmp_path / "w.pt", tiny_net(1))

    def boom(*a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError):
        save_checkpoint(path, tiny_net(2))
    monkeypatch.undo()
    assert load_checkpoint(path).config == tiny_net(1).config
    assert [p.name for p in tmp_path.iterdir()] == ["w.pt"]


def test_foreign_or_broken_files(tmp_path):
    with pytest.raises(CheckpointError, match="no such"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save({"model": {}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="format"):
        load_checkpoint(tmp_path / "other.pt")
