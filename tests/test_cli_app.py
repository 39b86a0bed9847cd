"""The placeholder app: it builds without launching, says it is not ready and predicts nothing."""

from __future__ import annotations

import os


def test_placeholder_app_says_not_ready_and_has_no_prediction() -> None:
    import app  # must not launch on import

    assert os.environ["GRADIO_ANALYTICS_ENABLED"] == "False"
    demo = app.build_demo()
    config = demo.get_config_file()
    assert config["dependencies"] == []  # no event handlers: nothing that could "predict"
    texts = [c.get("props", {}).get("value") for c in config["components"]]
    assert any(isinstance(t, str) and "Not ready yet" in t for t in texts)
