"""The thesis's three results, reproduced at a reduced budget.

    python -m grasp_demo.commands.experiments


1. pseudo-colouring vs channel replication vs a 1-channel first conv;
2. 1, 2, 3, 6 views, and max vs mean view pooling;
3. the LSTM vs the image-blind Markov baseline; greedy vs beam decoding.

Every variant is trained for the same number of epochs on the same generated set (so runs are
comparable whatever else the machine is doing), for each of several seeds (initialisation and
batch order), and scored on a test set generated with another seed, with the spec's margins
applied. Writes ``results.json``, ``results.md`` and three plots into ``--out-dir``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

VARIANTS = {  # name -> (pseudo-colouring mode, view pooling)
    "pseudo-colour (learned 1x1 net), max pool": ("learned", "max"),
    "channel replication, max pool": ("replicate", "max"),
    "1-channel first conv, max pool": ("gray1", "max"),
    "pseudo-colour, mean pool": ("learned", "mean"),
}
METRICS = ("valid_rate", "canonical_rate", "edit_distance", "nll", "final_accuracy")


@dataclass
class ExperimentConfig:
    """The reduced budget of every run; written into results.json."""

    n_train: int = 4000
    n_val: int = 300
    n_test: int = 700
    train_seed: int = 500
    val_seed: int = 501
    test_seed: int = 9001      # a seed no training set uses
    seeds: tuple[int, ...] = (0, 1, 2)
    epochs: int = 3
    batch_size: int = 32
    lr: float = 2e-3
    views: tuple[int, ...] = (1, 2, 3, 6)
    beam: int = 3
    threads: int = 2
    variants: tuple[str, ...] = field(default_factory=lambda: tuple(VARIANTS))


def _sets(cfg: ExperimentConfig, size: int):
    from ..data.scenes import generated_scene_set
    common = dict(size=size, n_views=6, jitter=True, workers=2, progress=False)
    train = generated_scene_set(cfg.n_train, cfg.train_seed, balanced=True, **common)
    val = generated_scene_set(cfg.n_val, cfg.val_seed, balanced=True, margins=True, **common)
    test = generated_scene_set(cfg.n_test, cfg.test_seed, balanced=True, margins=True, **common)
    return train, val, test


def _train_one(cfg: ExperimentConfig, variant: str, seed: int, train, val) -> tuple:
    from ..model import GraspNet, GraspNetConfig
    from ..training.loop import FitOptions, fit
    color, pool = VARIANTS[variant]
    torch.manual_seed(seed)
    net = GraspNet(GraspNetConfig(color=color, pool=pool))
    opts = FitOptions(epochs=cfg.epochs, batch_size=cfg.batch_size, lr=cfg.lr, seed=seed,
                      eval_every=10**9, patience=10**9, progress_bar=False)
    result = fit(net, train, val, opts)
    return net, result


def _score(net, test, cfg: ExperimentConfig, variant: str) -> dict:
    from ..training.evaluate import evaluate
    out = {"greedy": evaluate(net, test, beam=1), "beam": evaluate(net, test, beam=cfg.beam)}
    if VARIANTS[variant][0] == "learned":  # the views study, for both poolings
        for k in cfg.views:
            out[f"views{k}"] = evaluate(net, test.first_views(k), beam=1)
    return out


def run(cfg: ExperimentConfig, log=print) -> dict:
    """Train and score every (variant, seed); returns everything results.md is made from."""
    from ..model import GraspNetConfig
    from ..training.evaluate import evaluate_markov
    from ..training.loop import fit_markov
    torch.set_num_threads(cfg.threads)
    t0 = time.time()
    train, val, test = _sets(cfg, GraspNetConfig().image_size)
    log(f"data: {len(train)} train, {len(val)} val, {len(test)} test scenes "
        f"in {time.time() - t0:.0f} s")
    markov = fit_markov(train)
    runs = []
    for seed in cfg.seeds:
        for variant in cfg.variants:
            t1 = time.time()
            net, result = _train_one(cfg, variant, seed, train, val)
            scores = _score(net, test, cfg, variant)
            runs.append({"variant": variant, "seed": seed, "train_s": round(time.time() - t1, 1),
                         "scenes_per_s": result["scenes_per_s"], "scores": scores})
            log(f"{variant} seed {seed}: valid {scores['greedy']['valid_rate']:.3f} canonical "
                f"{scores['greedy']['canonical_rate']:.3f} ({time.time() - t1:.0f} s)")
    return {"config": asdict(cfg), "runs": runs,
            "markov": {"greedy": evaluate_markov(markov, test.labels, test.valids, beam=1),
                       "beam": evaluate_markov(markov, test.labels, test.valids, beam=cfg.beam)},
            "elapsed_s": round(time.time() - t0, 1)}


def _mean_std(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def _cell(values: list[float]) -> str:
    m, s = _mean_std(values)
    return f"{m:.3f} ± {s:.3f}"


def summarise(res: dict, key: str, variant: str) -> dict[str, list[float]]:
    """{metric: [value per seed]} of one variant's ``key`` scores (greedy, beam, views3, ...)."""
    runs = [r for r in res["runs"] if r["variant"] == variant and key in r["scores"]]
    return {m: [r["scores"][key][m] for r in runs] for m in METRICS}


def _table(rows: list[tuple[str, dict[str, list[float]]]]) -> list[str]:
    lines = ["| setup | valid rate | canonical rate | edit distance | NLL | final accuracy |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name, vals in rows:
        lines.append(f"| {name} | " + " | ".join(
            _cell(vals[m]) if vals[m] else "—" for m in METRICS) + " |")
    return lines


def _markov_row(res: dict, key: str) -> dict[str, list[float]]:
    return {m: [res["markov"][key][m]] for m in METRICS}


def plots(res: dict, out_dir: Path) -> list[str]:
    """Three matplotlib figures; returns their file names."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = []
    variants = [v for v in res["config"]["variants"] if VARIANTS[v][1] == "max"]
    fig, ax = plt.subplots(figsize=(7, 3.2))
    for j, metric in enumerate(("valid_rate", "canonical_rate")):
        ms = [_mean_std(summarise(res, "greedy", v)[metric]) for v in variants]
        ax.bar([i + 0.38 * j for i in range(len(variants))], [m for m, _ in ms], 0.38,
               yerr=[s for _, s in ms], capsize=3, label=metric.replace("_", " "))
    ax.set_xticks([i + 0.19 for i in range(len(variants))],
                  [v.split(",")[0] for v in variants], fontsize=8)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    ax.set_title("1. input stage (greedy, 6 views; mean ± std over seeds)", fontsize=9)
    names.append(_save(fig, out_dir / "results_input.png"))
    fig, ax = plt.subplots(figsize=(7, 3.2))
    views = res["config"]["views"]
    for v in [v for v in res["config"]["variants"] if VARIANTS[v][0] == "learned"]:
        ms = [_mean_std(summarise(res, f"views{k}", v)["valid_rate"]) for k in views]
        ax.errorbar(views, [m for m, _ in ms], yerr=[s for _, s in ms], marker="o", capsize=3,
                    label=f"{VARIANTS[v][1]} pooling")
    ax.axhline(res["markov"]["greedy"]["valid_rate"], ls="--", c="gray", label="Markov baseline")
    ax.set_xlabel("views given to the model (the first K of the ring)")
    ax.set_ylabel("valid rate")
    ax.set_xticks(views)
    ax.legend(fontsize=8)
    ax.set_title("2. does multi-view help? (greedy)", fontsize=9)
    names.append(_save(fig, out_dir / "results_views.png"))
    fig, ax = plt.subplots(figsize=(7, 3.2))
    best = variants[0]
    labels = ["LSTM greedy", f"LSTM beam {res['config']['beam']}", "Markov greedy",
              f"Markov beam {res['config']['beam']}"]
    vals = [_mean_std(summarise(res, "greedy", best)["valid_rate"]),
            _mean_std(summarise(res, "beam", best)["valid_rate"]),
            (res["markov"]["greedy"]["valid_rate"], 0.0),
            (res["markov"]["beam"]["valid_rate"], 0.0)]
    ax.bar(labels, [m for m, _ in vals], yerr=[s for _, s in vals], capsize=3)
    ax.set_ylim(0, 1)
    ax.set_ylabel("valid rate")
    ax.set_title("3. LSTM vs Markov baseline, greedy vs beam (6 views)", fontsize=9)
    names.append(_save(fig, out_dir / "results_decoders.png"))
    return names


def _save(fig, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    import matplotlib.pyplot as plt
    plt.close(fig)
    return path.name


def report(res: dict, out_dir: Path, command: str) -> str:
    """results.md: tables (mean ± std over seeds) and the plots."""
    c = res["config"]
    figs = plots(res, out_dir)
    first = c["variants"][0]
    lines = [
        "# Experiments: the thesis's three results at a reduced budget", "",
        f"Made by `{command}` in {res['elapsed_s'] / 60:.0f} min on this machine (2 CPU cores).",
        f"Budget per run: {c['epochs']} epochs over {c['n_train']} generated scenes (balanced, "
        f"jittered, seed {c['train_seed']}), batch {c['batch_size']}; seeds {list(c['seeds'])} "
        "(initialisation and batch order). Test: "
        f"{c['n_test']} scenes, seed {c['test_seed']}, balanced, jittered, margins applied. "
        "Mean ± standard deviation over seeds. This is far below the shipped model's budget: the "
        "figures compare setups with one another, they are not the shipped model's.", "",
        "## 1. Pseudo-colouring vs channel replication vs 1-channel input (greedy, 6 views)", ""]
    lines += _table([(v, summarise(res, "greedy", v)) for v in c["variants"]
                     if VARIANTS[v][1] == "max"])
    lines += ["", f"![input stage]({figs[0]})", "",
              "## 2. Number of views, max vs mean pooling (greedy)", ""]
    rows = []
    for v in [v for v in c["variants"] if VARIANTS[v][0] == "learned"]:
        rows += [(f"{VARIANTS[v][1]} pooling, {k} view{'s' * (k > 1)}",
                  summarise(res, f"views{k}", v)) for k in c["views"]]
    lines += _table(rows) + ["", f"![views]({figs[1]})", "",
                             "## 3. LSTM vs Markov baseline; greedy vs beam (6 views)", ""]
    lines += _table([(f"LSTM ({first}), greedy", summarise(res, "greedy", first)),
                     (f"LSTM ({first}), beam {c['beam']}", summarise(res, "beam", first)),
                     ("Markov baseline, greedy", _markov_row(res, "greedy")),
                     (f"Markov baseline, beam {c['beam']}", _markov_row(res, "beam"))])
    lines += ["", f"![decoders]({figs[2]})", "", "## Runs", "",
              "| variant | seed | train time (s) | scenes/s |", "| --- | --- | --- | --- |"]
    lines += [f"| {r['variant']} | {r['seed']} | {r['train_s']} | {r['scenes_per_s']} |"
              for r in res["runs"]]
    return "\n".join(lines) + "\n"


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Reproduce the thesis's three experiments")
    d = ExperimentConfig()
    p.add_argument("--out-dir", default="docs", help="where results.md/json and plots go")
    p.add_argument("--n-train", type=int, default=d.n_train)
    p.add_argument("--n-test", type=int, default=d.n_test)
    p.add_argument("--n-val", type=int, default=d.n_val)
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--seeds", default=",".join(map(str, d.seeds)), help="comma-separated")
    p.add_argument("--from-json", metavar="PATH",
                   help="only rewrite results.md from a results.json")
    return p


def main(argv: list[str] | None = None) -> int:
    args = get_args_parser().parse_args(argv)
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    command = "python -m grasp_demo.commands.experiments " + " ".join(argv if argv is not None
                                                             else sys.argv[1:])
    if args.from_json:
        res = json.loads(Path(args.from_json).read_text())
    else:
        cfg = ExperimentConfig(n_train=args.n_train, n_test=args.n_test, n_val=args.n_val,
                               epochs=args.epochs,
                               seeds=tuple(int(s) for s in args.seeds.split(",")))
        res = run(cfg)
        res["command"] = command
        (out_dir / "results.json").write_text(json.dumps(res, indent=1))
    (out_dir / "results.md").write_text(report(res, out_dir, res.get("command", command)))
    print(f"wrote {out_dir / 'results.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
