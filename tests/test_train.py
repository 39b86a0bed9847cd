"""The train and evaluate commands end to end on a tiny dataset, resuming, torchrun, fine-tuning."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from grasp_demo.checkpoint import load_checkpoint, read_checkpoint
from grasp_demo.training.evaluate import JSON_KEYS
from grasp_demo.training.loop import TrainError

ROOT = Path(__file__).resolve().parent.parent
TINY = ["--backbone", "tiny", "--image-size", "32", "--embed-dim", "16", "--hidden-dim", "32",
        "--batch-size", "4", "--val-fraction", "0.25", "--quiet", "--threads", "1"]


def _cli(*args: str, torchrun: int = 0, timeout: int = 240) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "grasp_demo", *args]
    if torchrun:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               f"--nproc_per_node={torchrun}", "-m", "grasp_demo", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)


def _in(*args: str) -> subprocess.CompletedProcess:
    """``_cli`` in this process (``grasp_demo.cli.main``; no interpreter start-up and torch
    import per call), for the commands that only read: evaluate, compare, and a train whose
    arguments are refused before anything is made."""
    from grasp_demo.cli import main
    out, err, threads = io.StringIO(), io.StringIO(), torch.get_num_threads()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(list(args))
    finally:
        torch.set_num_threads(threads)
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


@pytest.fixture(scope="module")
def trained(tiny_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("train") / "w" / "grasp_net.pt"
    r = _cli("train", "--data", str(tiny_dataset), *TINY, "--epochs", "2", "--aug-scale", "0.04",
             "--out", str(out), "--run-dir", str(out.parent / "run"))
    assert r.returncode == 0, r.stderr
    return out


def test_train_writes_checkpoint_markov_and_run_config(trained):
    ckpt = read_checkpoint(trained)
    for key in ("model", "config", "vocab", "preprocessing", "metrics", "data_recipe",
                "git_commit", "markov", "train_args", "ood"):
        assert key in ckpt, key
    assert ckpt["data_recipe"]["source"] == "data" and ckpt["data_recipe"]["n_train"] == 6
    ood = load_checkpoint(trained).ood  # fitted on the training scenes, calibrated on validation
    assert (ood.info["n_fit"], ood.info["n_calib"], len(ood.calib)) == (6, 2, 2)
    assert ckpt["metrics"]["val"]["n"] == 2 and ckpt["metrics"]["steps"] == 4
    assert json.loads((trained.parent / "markov.json").read_text())["kind"] == "markov"
    cfg = json.loads((trained.parent / "run" / "config.json").read_text())
    assert cfg["model"]["backbone"] == "tiny" and cfg["augment"]["p_all_views"] == 0.5
    assert cfg["augment"]["scale"] == 0.04 and cfg["train"]["aug_scale"] == 0.04
    assert not [p for p in trained.parent.iterdir() if p.name.endswith(".tmp")]


def test_resume_continues_and_refuses_to_clobber(trained, tiny_dataset):
    run = trained.parent / "run"
    again = _cli("train", "--data", str(tiny_dataset), *TINY, "--epochs", "3", "--out",
                 str(trained), "--run-dir", str(run))
    assert again.returncode == 2 and "--resume" in again.stderr
    r = _cli("train", "--data", str(tiny_dataset), *TINY, "--epochs", "3", "--out", str(trained),
             "--run-dir", str(run), "--resume")
    assert r.returncode == 0, r.stderr
    assert read_checkpoint(trained)["metrics"]["steps"] == 6  # 4 before, one more epoch of 2


def test_bf16_weight_average_and_new_model_options_train_and_resume(tiny_dataset, tmp_path):
    out, run = tmp_path / "w" / "grasp_net.pt", tmp_path / "w" / "run"
    flags = [*TINY, "--precision", "bf16", "--ema", "0.9", "--ema-log-raw", "--coords",
             "--head-max", "--keep", "last", "--out", str(out), "--run-dir", str(run)]
    r = _cli("train", "--data", str(tiny_dataset), *flags, "--epochs", "2")
    assert r.returncode == 0, r.stderr
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["train"]["precision"] == "bf16" and cfg["train"]["ema"] == 0.9
    assert cfg["model"]["coords"] is True and cfg["model"]["head_max"] is True
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert len(log) == 2 and all(set(h["raw"]) == {"valid_rate", "canonical_rate", "nll"}
                                 for h in log)
    assert read_checkpoint(run / "last.pt")["ema"]["n_averaged"] == 4
    r = _cli("train", "--data", str(tiny_dataset), *flags, "--epochs", "3", "--resume")
    assert r.returncode == 0, r.stderr
    assert read_checkpoint(run / "last.pt")["ema"]["n_averaged"] == 6  # the average went on
    ckpt = load_checkpoint(out)
    assert ckpt.config.coords and ckpt.metrics["steps"] == 6
    assert ckpt.metrics["val"]["step"] == 6 and "step" in ckpt.metrics["val_best"]  # --keep last
    r = _in("train", "--data", str(tiny_dataset), *TINY, "--precision", "fp8",
            "--out", str(tmp_path / "x.pt"))
    assert r.returncode == 2 and "bf16" in r.stderr and "Traceback" not in r.stderr


def test_model_flags_set_the_config():
    from grasp_demo.commands.train import TrainError, get_args_parser, model_config
    parse = lambda *a: get_args_parser().parse_args(["--generate", "10", *a])  # noqa: E731
    cfg = model_config(parse("--fovea", "24", "--context-size", "32", "--resize-first"))
    assert (cfg.fovea, cfg.context_size, cfg.resize_first) == (24, 32, True)
    assert not model_config(parse("--fovea", "24")).resize_first
    cfg = model_config(parse("--fovea", "24", "--context-size", "32", "--middle", "64"))
    assert cfg.middle == 64
    assert model_config(parse("--fovea", "24")).middle == 0
    with pytest.raises(TrainError, match="middle"):
        model_config(parse("--middle", "64"))  # the crop is resized to --context-size
    with pytest.raises(TrainError, match="coords"):
        model_config(parse("--resize-first", "--coords"))
    cfg = model_config(parse("--fovea", "24", "--context-size", "32", "--context-stem", "patch"))
    assert (cfg.context_stem, cfg.patch) == ("patch", 8)
    assert model_config(parse("--fovea", "24")).context_stem == "resize"
    with pytest.raises(TrainError, match="context_stem"):
        model_config(parse("--context-stem", "patch"))  # no --context-size to reach
    assert model_config(parse()).dropout == 0.1
    assert model_config(parse("--dropout", "0")).dropout == 0.0
    with pytest.raises(TrainError, match="dropout"):
        model_config(parse("--dropout", "1"))


def test_aug_key_value_sets_the_augmentation():
    from grasp_demo.commands.train import augment_config, get_args_parser
    parse = lambda *a: get_args_parser().parse_args(["--generate", "10", *a])  # noqa: E731
    cfg = augment_config(parse("--aug", "blur=0", "--aug", "noise=0.01", "--aug-scale", "0.02",
                               "--aug", "shuffle_views=false"))
    assert (cfg.blur, cfg.noise, cfg.scale, cfg.shuffle_views) == (0.0, 0.01, 0.02, False)
    assert cfg.gamma == 0.35  # the rest keep their defaults
    for bad, words in (("blurr=0", "KEY=VALUE"), ("blur", "KEY=VALUE"), ("noise=x", "float"),
                       ("p_all_views=2", "between 0 and 1"), ("shuffle_views=maybe", "bool"),
                       ("max_views=0", "between 1 and 12"), ("max_views=2.5", "int")):
        with pytest.raises(TrainError, match=words):
            augment_config(parse("--aug", bad))


def test_bad_arguments_give_a_message(tiny_dataset, tmp_path):
    r = _in("train", "--data", str(tiny_dataset), *TINY, "--pool", "median",
            "--out", str(tmp_path / "x.pt"))
    assert r.returncode == 2 and "max" in r.stderr and "Traceback" not in r.stderr
    r = _in("train", "--data", str(tmp_path / "none"), *TINY, "--out", str(tmp_path / "x.pt"))
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_evaluate_json_keys(trained, tiny_dataset):
    for model, weights in (("lstm", trained), ("markov", trained.parent / "markov.json")):
        r = _in("evaluate", "--data", str(tiny_dataset), "--weights", str(weights),
                 "--model", model, "--views", "2", "--beam", "2", "--json")
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        assert tuple(out)[:len(JSON_KEYS)] == JSON_KEYS and out["n"] == 8
        assert out["model"] == model and out.get("mirror") is (True if model == "lstm" else None)
        assert 0 <= out["valid_rate"] <= 1 and out["nll"] > 0
    nll = {}
    for flag in ("--mirror", "--no-mirror"):
        r = _in("evaluate", "--data", str(tiny_dataset), "--weights", str(trained), flag, "--json")
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        nll[out["mirror"]] = out["nll"]
    assert set(nll) == {True, False} and nll[True] != nll[False]  # two different models
    r = _in("evaluate", "--data", str(tiny_dataset), "--weights", str(trained), "--views", "13")
    assert r.returncode == 2 and "--views" in r.stderr
    r = _in("evaluate", "--data", str(tiny_dataset), "--weights", str(trained), "--beam", "1",
             "--by-strategy", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert tuple(out)[:len(JSON_KEYS)] == JSON_KEYS
    assert sum(s["n"] for s in out["by_strategy"].values()) == 8
    wrong = sum(k for _, _, k in out["confusions"])
    right = sum(s["n"] * s["valid_rate"] for s in out["by_strategy"].values())
    assert right == pytest.approx(8 * out["valid_rate"]) and wrong <= 8 - round(right)
    r = _in("evaluate", "--data", str(tiny_dataset), "--model", "markov", "--by-strategy")
    assert r.returncode == 2 and "--model lstm" in r.stderr and "Traceback" not in r.stderr
    r = _in("evaluate", "--data", str(tiny_dataset), "--weights", str(trained), "--beam", "1",
             "--calibration", "--json")
    assert r.returncode == 0, r.stderr
    cal = json.loads(r.stdout)["calibration"]
    assert sum(b[2] for b in cal["bins"]) == 8 and 0 <= cal["ece"] <= 1
    right = sum(b[2] * b[4] for b in cal["bins"])
    assert right == pytest.approx(8 * out["valid_rate"])  # the same greedy answers as above
    assert all(0 <= b[3] <= 1 and b[0] <= b[3] <= b[1] for b in cal["bins"])
    r = _in("evaluate", "--data", str(tiny_dataset), "--weights", str(trained), "--calibration")
    assert r.returncode == 0 and "ece" in r.stdout and "p >= 0.9" in r.stdout, r.stderr
    r = _in("evaluate", "--data", str(tiny_dataset), "--model", "markov", "--calibration")
    assert r.returncode == 2 and "--calibration needs --model lstm" in r.stderr


def test_torchrun_two_processes(tiny_dataset, tmp_path):
    """Each rank validates every second scene; the metrics are those of the whole set."""
    from grasp_demo.data.scenes import load_scene_set
    from grasp_demo.training.evaluate import evaluate
    out = tmp_path / "ddp" / "grasp_net.pt"
    flags = [a for a in TINY if a not in ("--val-fraction", "0.25")]
    r = _cli("train", "--data", str(tiny_dataset), *flags, "--val-data", str(tiny_dataset),
             "--epochs", "2", "--out", str(out), "--run-dir", str(tmp_path / "ddp" / "run"),
             torchrun=2)
    assert r.returncode == 0, r.stderr[-3000:]
    ckpt = load_checkpoint(out)
    assert ckpt.metrics["world_size"] == 2
    assert ckpt.metrics["steps"] == 2  # 8 training scenes, 4 per rank, batches of 4: 1 a epoch
    val = ckpt.metrics["val"]  # the best validation, whose weights were saved
    again = evaluate(ckpt.model, load_scene_set(tiny_dataset, 32))  # one process, all 8 scenes
    assert val["n"] == again["n"] == 8
    for key in ("valid_rate", "canonical_rate", "edit_distance", "final_accuracy"):
        assert val[key] == again[key], key
    assert val["nll"] == pytest.approx(again["nll"], rel=1e-4)


def test_torchrun_local_sgd_averages_the_processes_models(tiny_dataset, tmp_path):
    """Two processes stepping alone (--local-sgd 3: two steps in all, none of them an averaging
    step) on their own halves of the scenes: averaged before each validation, so the validation
    gathered from both halves is that of the one model saved."""
    from grasp_demo.data.scenes import load_scene_set
    from grasp_demo.training.evaluate import evaluate
    out, run = tmp_path / "lsgd" / "grasp_net.pt", tmp_path / "lsgd" / "run"
    flags = [a for a in TINY if a not in ("--val-fraction", "0.25")]
    r = _cli("train", "--data", str(tiny_dataset), *flags, "--val-data", str(tiny_dataset),
             "--epochs", "2", "--local-sgd", "3", "--ema", "0.5", "--out", str(out),
             "--run-dir", str(run), torchrun=2)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads((run / "config.json").read_text())["train"]["local_sgd"] == 3
    ckpt = load_checkpoint(out)
    assert ckpt.metrics["world_size"] == 2 and ckpt.metrics["steps"] == 2
    val = ckpt.metrics["val"]
    again = evaluate(ckpt.model, load_scene_set(tiny_dataset, 32))
    assert val["n"] == again["n"] == 8
    assert val["nll"] == pytest.approx(again["nll"], rel=1e-4)
    r = _in("train", "--data", str(tiny_dataset), *TINY, "--local-sgd", "-1",
            "--out", str(tmp_path / "x.pt"))
    assert r.returncode == 2 and "--local-sgd" in r.stderr and "Traceback" not in r.stderr


def test_compare_splits_two_models_answers_scene_by_scene(trained, tiny_dataset, tmp_path):
    from grasp_demo.data.generate import generate_dataset
    from grasp_demo.world.sampler import SamplerOptions
    more = tmp_path / "more"
    generate_dataset(more, 5, seed=11, n_views=6, size=32, options=SamplerOptions(), workers=1,
                     progress=False)
    shipped = str(ROOT / "weights" / "grasp_net.pt")
    r = _in("compare", str(trained), shipped, "--data", str(tiny_dataset), "--data", str(more),
             "--beam", "1", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    rows = [out["sets"][str(d)] for d in (tiny_dataset, more)]
    for d, row in zip((tiny_dataset, more), rows):
        for w, side in ((trained, "a"), (shipped, "b")):  # the rates are evaluate's
            ev = json.loads(_in("evaluate", "--data", str(d), "--weights", str(w), "--beam", "1",
                                 "--json").stdout)
            assert (row[f"valid_{side}"], row[f"canonical_{side}"]) == (ev["valid_rate"],
                                                                         ev["canonical_rate"])
        assert row["valid_a"] - row["valid_b"] == pytest.approx(
            (row["only_a"] - row["only_b"]) / row["n"])
    pooled = out["pooled"]
    assert pooled["n"] == 13 and pooled["only_a"] == sum(r["only_a"] for r in rows)
    assert pooled["only_b"] == sum(r["only_b"] for r in rows)
    same = json.loads(_in("compare", str(trained), str(trained), "--data", str(more),
                           "--json").stdout)
    assert "pooled" not in same and same["sets"][str(more)]["only_a"] == 0
    assert same["sets"][str(more)]["only_b"] == 0 and same["sets"][str(more)]["sign_p"] == 1.0
    text = _in("compare", str(trained), shipped, "--data", str(more), "--beam", "1")
    assert text.returncode == 0 and "right only by A" in text.stdout
    listed = json.loads(_in("compare", str(trained), shipped, "--data", str(tiny_dataset),
                            "--data", str(more), "--beam", "1", "--changed", "--json").stdout)
    for d, row in zip((tiny_dataset, more), rows):  # the scenes behind each split, no others
        changed = listed["sets"][str(d)]["changed"]
        assert [c["right_by"] for c in changed].count("a") == row["only_a"]
        assert [c["right_by"] for c in changed].count("b") == row["only_b"]
        assert all(c["a"] != c["b"] and 0 <= c["p_a"] <= 1 and 0 <= c["p_b"] <= 1
                   for c in changed)
    assert any(listed["sets"][str(d)]["changed"] for d in (tiny_dataset, more))
    bad = _in("compare", str(trained), shipped, "--data", str(tmp_path / "none"))
    assert bad.returncode == 2 and "none" in bad.stderr and "Traceback" not in bad.stderr
    bad = _in("compare", str(trained), str(tmp_path / "x.pt"), "--data", str(more))
    assert bad.returncode == 2 and "x.pt" in bad.stderr and "Traceback" not in bad.stderr


def test_lr_schedule_and_time_progress():
    from grasp_demo.training.loop import TrainState, lr_at
    assert lr_at(0.0, 1.0) == pytest.approx(0.1)
    assert lr_at(0.03, 1.0) == pytest.approx(1.0)
    assert lr_at(1.0, 1.0) == pytest.approx(0.02)
    # linear decay: halfway through the decay, halfway between the peak and the floor
    assert lr_at(0.515, 1.0, floor=0.0, schedule="linear") == pytest.approx(0.5)
    assert lr_at(1.0, 1.0, floor=0.0, schedule="linear") == 0.0
    assert lr_at(0.515, 1.0) == pytest.approx(0.51)  # cosine: the same point at the middle
    assert lr_at(0.3, 1.0) > lr_at(0.3, 1.0, schedule="linear")  # and above linear before it
    s = TrainState(step=1, total_steps=100, budget_s=10.0, elapsed_before=5.0)
    assert s.progress >= 0.5


def test_fine_tune_on_corrections(trained, tmp_path):
    from model_support import synthetic_scenes

    from grasp_demo.training.fine_tune import FineTuneOptions, fine_tune
    scenes = synthetic_scenes(4)
    examples = [(scenes.views[i].numpy(), scenes.labels[i]) for i in range(4)]
    seen = []
    options = FineTuneOptions(n_replay=8, n_val=4, epochs=1, batch_size=4, repeat=1)
    path, metrics = fine_tune(trained, examples, out=tmp_path / "ft.pt", options=options,
                              progress=seen.append)
    assert path.is_file() and seen and seen[-1]["step"] == seen[-1]["total"]
    assert set(metrics) >= {"before", "after", "examples_exact", "steps", "elapsed_s"}
    assert metrics["steps"] == 3  # (4 corrections + 8 replay scenes) / batch 4, one epoch
    assert load_checkpoint(path).data_recipe["source"] == "fine_tune"
    assert load_checkpoint(path).config == load_checkpoint(trained).config


def test_margins_flag_leaves_in_margin_scenes_out_of_generated_training_data():
    import torch

    from grasp_demo.commands.train import generated_scene_set, get_args_parser, load_data
    args = get_args_parser().parse_args(["--generate", "6", "--margins", "--val-n", "2",
                                         "--workers", "1", "--seed", "3"])
    train, _, recipe = load_data(args, 32, progress=False)
    assert recipe["margins"] is True and recipe["n_train"] == 6
    same = generated_scene_set(6, 3, size=32, margins=True, workers=1, progress=False)
    plain = generated_scene_set(6, 3, size=32, margins=False, workers=1, progress=False)
    assert torch.equal(train.views, same.views) and train.valids == same.valids
    assert train.valids != plain.valids  # seed 3 draws in-margin scenes that --margins skips


def test_near_flag_shapes_the_training_scenes_and_not_the_validation_set():
    import torch

    from grasp_demo.commands.train import (
        TrainError,
        _check,
        generated_scene_set,
        get_args_parser,
        load_data,
    )
    from grasp_demo.world.labeler import near_boundary
    from grasp_demo.world.sampler import SamplerOptions, sample_scene
    parse = get_args_parser().parse_args
    base = ["--generate", "4", "--margins", "--val-n", "3", "--workers", "1", "--seed", "3"]
    train, val, recipe = load_data(parse([*base, "--near", "1"]), 32, progress=False)
    assert recipe["near"] == 1.0 and recipe["near_band"] == 0.3 and "near" not in recipe["val"]
    same = generated_scene_set(4, 3, size=32, margins=True, near=1.0, workers=1, progress=False)
    assert torch.equal(train.views, same.views)
    near = SamplerOptions(margins=True, near=1.0)
    assert all(near_boundary(sample_scene(3, i, near).dims, 0.3) for i in range(4))
    _, plain_val, _ = load_data(parse(base), 32, progress=False)
    assert torch.equal(val.views, plain_val.views)  # validation is drawn as always
    listed = load_data(parse([*base, "--near", "1", "--near-strategies", "top"]), 32,
                       progress=False)[2]
    assert listed["near_strategies"] == ("TOP",) and recipe["near_strategies"] is None
    hard = load_data(parse([*base, "--hard-appearance-share", "1"]), 32, progress=False)
    assert hard[2]["hard_appearance_share"] == 1.0 and recipe["hard_appearance_share"] == 0.0
    assert torch.equal(hard[1].views, plain_val.views)  # validation is drawn as always
    assert not torch.equal(hard[0].views, load_data(parse(base), 32, progress=False)[0].views)
    with pytest.raises(TrainError, match="--hard-appearance-share -0.1: "
                                         "the hard-appearance share must be from 0 to 1"):
        _check(parse([*base, "--hard-appearance-share", "-0.1"]))
    for bad in (["--near", "2"], ["--near", "0.5", "--near-band", "1"],
                ["--near", "0.5", "--near-strategies", "TOP,GRASP"]):
        with pytest.raises(TrainError, match="--near"):
            _check(parse([*base, *bad]))


@pytest.mark.parametrize("by_stream", [True, False])
def test_train_step_augments_by_stream_where_the_model_reads_gray_windows(monkeypatch, by_stream):
    """A --resize-first fovea model without blur gets its augmentation on what its streams read
    (augment_streams), unless by_stream=False; both train (finite loss, weights move)."""
    import torch

    from grasp_demo.model import AugmentConfig, GraspNet, GraspNetConfig
    from grasp_demo.model.batch import SceneSet
    from grasp_demo.training import loop as trainer
    calls = {"streams": 0, "batch": 0}
    for name, key in (("augment_streams", "streams"), ("augment_batch", "batch")):
        real = getattr(trainer, name)

        def spy(*a, _real=real, _key=key, **k):
            calls[_key] += 1
            return _real(*a, **k)
        monkeypatch.setattr(trainer, name, spy)
    g = torch.Generator().manual_seed(0)
    items = [(torch.randint(0, 256, (3, 64, 64), generator=g, dtype=torch.uint8).numpy(),
              ["reach:top", "close:power"], None) for _ in range(4)]
    scenes = SceneSet.from_items(items, 64)
    torch.manual_seed(0)
    net = GraspNet(GraspNetConfig(image_size=64, fovea=16, context_size=16, resize_first=True,
                                  embed_dim=16, hidden_dim=32))
    before = [p.detach().clone() for p in net.parameters()]
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    r = trainer.train_one_epoch(net, opt, scenes, trainer.TrainState(total_steps=2),
                                batch_size=2, lr=1e-3, augment=AugmentConfig(blur=0.0),
                                by_stream=by_stream)
    assert r["steps"] == 2 and torch.isfinite(torch.tensor(r["loss"]))
    assert calls == ({"streams": 2, "batch": 0} if by_stream else {"streams": 0, "batch": 2})
    assert any(not torch.equal(a, b) for a, b in zip(before, net.parameters()))
