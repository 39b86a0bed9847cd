"""The one place checkpoints are written and read (the CLIs, the app and retraining share it).

A checkpoint is a dict of plain data: the model's state dict (saved from the unwrapped module),
its config, vocabulary, preprocessing, metrics, the data recipe, the git commit, the CPU's
instruction set it was computed with (``cpu``: another set rounds differently, so a run there
ends with other weights; README, "Train and evaluate"), and optionally the
optimizer/schedule state for resuming, the Markov baseline and the OOD statistics
(``grasp_demo.ood``, under "ood"). It is written atomically (temp file
in the same folder, then ``os.replace``) and read with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

FORMAT = "grasp_demo.checkpoint/1"
REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_WEIGHTS = REPO_ROOT / "weights" / "grasp_net.pt"
DEFAULT_MARKOV = REPO_ROOT / "weights" / "markov.json"
# Caps on the instruction sets PyTorch's kernels use (oneDNN, MKL, ATen), read at start-up
ISA_CAPS = ("ONEDNN_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS", "ATEN_CPU_CAPABILITY")


class CheckpointError(Exception):
    """A checkpoint that is missing, unreadable or not one of ours."""


@dataclass
class Checkpoint:
    """A loaded checkpoint: the model (eval mode, CPU unless asked) and all saved with it."""

    model: Any  # GraspNet
    config: Any  # GraspNetConfig
    vocab: tuple[str, ...]
    preprocessing: dict
    metrics: dict = field(default_factory=dict)
    data_recipe: dict = field(default_factory=dict)
    git_commit: str | None = None
    path: str | None = None
    raw: dict = field(default_factory=dict)

    def markov(self):
        """The Markov baseline stored in this checkpoint, or None."""
        from .model.markov import MarkovModel
        return MarkovModel.from_dict(self.raw["markov"]) if self.raw.get("markov") else None

    @property
    def ood(self):
        """The OOD statistics stored under "ood" (``grasp_demo.ood.OODStats``), or None when
        the checkpoint has none (OOD is then unavailable). Read once; a malformed entry raises
        CheckpointError."""
        if "_ood" not in self.__dict__:
            from .ood import OODError, OODStats
            entry = self.raw.get("ood")
            try:
                self.__dict__["_ood"] = OODStats.from_dict(entry) if entry else None
            except OODError as exc:
                raise CheckpointError(f"{self.path}: {exc}") from None
        return self.__dict__["_ood"]


def git_commit() -> str | None:
    """The repository's HEAD commit (with "-dirty" when tracked files changed), or None."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=REPO_ROOT, capture_output=True, text=True, timeout=10).stdout
        return head + ("-dirty" if dirty.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def save_checkpoint(path: str | os.PathLike, model: torch.nn.Module, *,
                    metrics: dict | None = None, data_recipe: dict | None = None,
                    extra: dict | None = None) -> Path:
    """Write ``model`` (a GraspNet, or a DDP wrapper around one) atomically to ``path``.

    ``extra`` holds further plain entries (optimizer state, epoch, markov, train args...).
    """
    net = getattr(model, "module", model)  # never save the DDP wrapper
    cfg = net.config
    ckpt = {"format": FORMAT, "model": {k: v.detach().cpu() for k, v in net.state_dict().items()},
            "config": cfg.to_dict(), "vocab": list(cfg.vocab),
            "preprocessing": cfg.preprocessing(), "metrics": dict(metrics or {}),
            "data_recipe": dict(data_recipe or {}), "git_commit": git_commit(),
            "torch_version": str(torch.__version__), "cpu": cpu_isa(), **(extra or {})}
    return _write_atomic(path, ckpt)


def cpu_isa() -> dict:
    """The instruction set ATen's CPU kernels use here, and the caps set in the environment."""
    return {"capability": torch.backends.cpu.get_cpu_capability(),
            **{k: os.environ[k] for k in ISA_CAPS if k in os.environ}}


def save_ood(path: str | os.PathLike, stats: Any, out: str | os.PathLike | None = None) -> Path:
    """Store OOD statistics (``grasp_demo.ood.OODStats``) in the checkpoint at ``path`` under
    "ood", atomically, in place or as a new checkpoint ``out``; every other entry, the weights
    first, is written back as it was read."""
    ckpt = read_checkpoint(path)
    ckpt["ood"] = stats.to_dict()
    return _write_atomic(Path(out if out is not None else path), ckpt)


def _write_atomic(path: str | os.PathLike, ckpt: dict) -> Path:
    """torch.save to a temp file in the same folder, fsync, then os.replace: never half-written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(ckpt, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; a checkpoint is an ordinary file to share
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_checkpoint(path: str | os.PathLike) -> dict:
    """The raw checkpoint dict; CheckpointError when missing, unreadable or foreign."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for corrupt files
        raise CheckpointError(f"{path}: cannot read checkpoint: {exc}") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a grasp_demo checkpoint (expected format {FORMAT})")
    return ckpt


def load_checkpoint(path: str | os.PathLike = DEFAULT_WEIGHTS, *,
                    device: str | torch.device = "cpu") -> Checkpoint:
    """Rebuild the model from a checkpoint; the model comes back in eval mode on ``device``."""
    from .model import GraspNet, GraspNetConfig

    ckpt = read_checkpoint(path)
    config = GraspNetConfig.from_dict(ckpt["config"])
    model = GraspNet(config)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: weights do not match the saved config: {exc}") from exc
    model.to(device).eval()
    return Checkpoint(model=model, config=config, vocab=tuple(ckpt["vocab"]),
                      preprocessing=ckpt["preprocessing"], metrics=ckpt.get("metrics", {}),
                      data_recipe=ckpt.get("data_recipe", {}), git_commit=ckpt.get("git_commit"),
                      path=str(path), raw=ckpt)
