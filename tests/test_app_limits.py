"""Memory of the running app (a subprocess of ``app.py``) under decompression-bomb uploads.

Twelve 6300 x 6300 16-bit all-zero PNGs are 77 KB each and 79 MB each once decoded. One
``/predict`` of them must raise the server's peak resident memory by at most 300 MB, or be
refused within a second. The peak is the kernel's (``VmHWM``, reset through ``clear_refs``
after a warm-up request), so it counts every allocation, not a sample of them.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from app_support import EXAMPLE_VIEWS, REPO, free_port, make_checkpoint, wait_up
from gradio_client import Client, handle_file
from png_support import zero_16bit_views

MAX_RISE_MB = 300.0


def _status(pid: int, key: str) -> float:
    """A memory figure of /proc/<pid>/status in MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024.0
    raise KeyError(key)


@pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="needs Linux /proc")
def test_twelve_decompression_bombs_stay_within_300_mb(tmp_path) -> None:
    weights = make_checkpoint(tmp_path / "w" / "grasp_net.pt")
    bombs = zero_16bit_views(tmp_path / "bombs")
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, str(REPO / "app.py"), "--port", str(port),
                             "--data-dir", str(tmp_path / "data"), "--weights", str(weights),
                             "--no-warm-up"],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        url = f"http://127.0.0.1:{port}/"
        wait_up(url, proc)
        client = Client(url, verbose=False)
        client.predict([handle_file(p) for p in EXAMPLE_VIEWS], 3, 3, api_name="/predict")
        Path(f"/proc/{proc.pid}/clear_refs").write_text("5")  # peak := now
        before = _status(proc.pid, "VmRSS")
        t0 = time.perf_counter()
        try:
            client.predict([handle_file(p) for p in bombs], 3, 3, api_name="/predict")
            refused = None
        except Exception as exc:  # a refusal must come fast and say why
            refused = str(exc)
        seconds = time.perf_counter() - t0
        rise = _status(proc.pid, "VmHWM") - before
    finally:
        proc.terminate()
        proc.wait(30)
    if refused is not None:
        assert seconds <= 1.0 and refused, (seconds, refused)
    else:
        assert rise <= MAX_RISE_MB, f"peak RSS rose by {rise:.0f} MB ({seconds:.1f} s)"
