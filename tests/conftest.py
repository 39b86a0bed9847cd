"""Shared test setup.

Gradio is kept offline before anything can import it: no analytics, no Hugging Face Hub calls.
"""

from __future__ import annotations

import os

os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"
os.environ["HF_HUB_OFFLINE"] = "1"

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small generated dataset (8 scenes, 6 views of 32 px, balanced), made once per session.

    Treat it as read-only: other tests share it.
    """
    from grasp_demo.data.generate import generate_dataset
    from grasp_demo.world.sampler import SamplerOptions

    out = tmp_path_factory.mktemp("tiny") / "tiny"
    generate_dataset(out, 8, seed=3, n_views=6, size=32, options=SamplerOptions(balanced=True),
                     workers=1, progress=False)
    return out
