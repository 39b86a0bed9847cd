"""The experiments report: mean ± std over seeds, every table and plot (from a results dict)."""

from grasp_demo.commands.experiments import METRICS, VARIANTS, ExperimentConfig, report, summarise


def _scores(valid: float) -> dict:
    return {m: valid for m in METRICS}


def _results() -> dict:
    cfg = ExperimentConfig(seeds=(0, 1))
    runs = []
    for seed, bump in ((0, 0.0), (1, 0.2)):
        for i, variant in enumerate(VARIANTS):
            scores = {"greedy": _scores(0.5 + bump - 0.1 * i), "beam": _scores(0.6 + bump)}
            if VARIANTS[variant][0] == "learned":
                scores.update({f"views{k}": _scores(0.1 * k + bump) for k in cfg.views})
            runs.append({"variant": variant, "seed": seed, "train_s": 1.0, "scenes_per_s": 9.0,
                         "scores": scores})
    markov = {"greedy": _scores(0.25), "beam": _scores(0.25)}
    from dataclasses import asdict
    return {"config": asdict(cfg), "runs": runs, "markov": markov, "elapsed_s": 60.0}


def test_summaries_and_report(tmp_path):
    res = _results()
    first = next(iter(VARIANTS))
    assert summarise(res, "greedy", first)["valid_rate"] == [0.5, 0.7]
    text = report(res, tmp_path, "python -m grasp_demo.commands.experiments")
    # mean 0.6, sample std of (0.5, 0.7) = 0.141
    assert "| pseudo-colour (learned 1x1 net), max pool | 0.600 ± 0.141 |" in text
    assert "| Markov baseline, greedy | 0.250 ± 0.000 |" in text
    assert "| mean pooling, 6 views | 0.700 ± 0.141 |" in text
    for name in ("results_input.png", "results_views.png", "results_decoders.png"):
        assert (tmp_path / name).stat().st_size > 1000
        assert f"]({name})" in text
