"""Shared helpers of the app tests: a tiny real checkpoint, test images, an in-process server.

The checkpoint is a real GraspNet of a tiny config (randomly initialised, saved with the model
package's own ``save_checkpoint``), with a Markov baseline fitted on the seven strategies.
"""

from __future__ import annotations

import atexit
import io
import os
import socket
import subprocess
import time
import urllib.request
from pathlib import Path

os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"
os.environ["HF_HUB_OFFLINE"] = "1"

import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
EXAMPLE_VIEWS = sorted(str(p) for p in (REPO / "examples" / "top" / "s000000").glob("*.png"))
_SERVERS: dict[str, tuple[Path, tuple]] = {}  # key: (data folder, (url, demo))


def make_checkpoint(path: Path, seed: int = 0) -> Path:
    """A tiny real checkpoint (32 px, 'tiny' backbone) with a Markov baseline inside."""
    import torch

    from grasp_demo.checkpoint import save_checkpoint
    from grasp_demo.model import GraspNet, GraspNetConfig, MarkovModel
    from grasp_demo.spec import STRATEGIES

    torch.manual_seed(seed)
    cfg = GraspNetConfig(backbone="tiny", image_size=32, embed_dim=16, hidden_dim=32,
                         color_hidden=4)
    markov = MarkovModel().fit([[(seq, 1.0)] for seq in STRATEGIES.values()])
    return save_checkpoint(path, GraspNet(cfg), extra={"markov": markov.to_dict()},
                           metrics={"note": "random tiny model for tests"})


def image_bytes(fmt: str = "PNG", mode: str = "L", size=(40, 30), **save) -> bytes:
    """An image with some structure (a gradient and a square) in the given format and mode."""
    h, w = size[1], size[0]
    a = (np.add.outer(np.arange(h), np.arange(w)) * 255 // (h + w)).astype(np.uint8)
    a[h // 4:h // 2, w // 4:w // 2] = 250
    img = Image.fromarray(a)
    if mode == "I;16":
        img = Image.fromarray(a.astype(np.uint16) * 257)
    elif mode != "L":
        img = img.convert(mode)
    buf = io.BytesIO()
    img.save(buf, format=fmt, **save)
    return buf.getvalue()


def parts(paths) -> list[tuple]:
    """The multipart ``views`` parts of these files, as httpx takes them."""
    return [("views", (Path(p).name, Path(p).read_bytes(), "image/png")) for p in paths]


def write(path: Path, data: bytes) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return str(path)


def running(pid: int) -> bool:
    """Whether a process is alive (Linux /proc): a zombie nobody reaps is gone too."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(key: str, data_dir: Path, weights: Path, users=None) -> tuple[str, object]:
    """Start (once per key and data folder) an in-process server; returns (url, demo).

    A module fixture made again in the same worker (xdist's worksteal can split a module)
    brings a new data folder: it gets a new server, not the one serving the old folder."""
    if key in _SERVERS:
        folder, served = _SERVERS[key]
        if folder == Path(data_dir):
            return served
        served[1].close()
    from grasp_demo.app import build_demo, launch_kwargs, queued

    demo = build_demo(data_dir, weights=weights, users=users)
    demo.grasp_ctx.regression_n = 40  # retraining judged on 40 scenes, not the default: fast tests
    _, url, _ = queued(demo).launch(
        server_name="127.0.0.1", server_port=free_port(), prevent_thread_lock=True, quiet=True,
        **launch_kwargs(demo))
    _SERVERS[key] = (Path(data_dir), (url, demo))
    atexit.register(demo.close)
    return url, demo


class Req:
    """A stand-in for gr.Request: the logged-in user's name."""

    def __init__(self, username):
        self.username = username


def wait_up(url: str, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    """Wait until a server started as ``proc`` answers ``url``; its stderr if it exits first."""
    end = time.time() + timeout
    while time.time() < end:
        if proc.poll() is not None:
            raise AssertionError(f"server exited: {proc.stderr.read().decode()[-2000:]}")
        try:
            urllib.request.urlopen(url, timeout=2)
            return
        except OSError:
            time.sleep(0.3)
    raise AssertionError("server did not come up")
