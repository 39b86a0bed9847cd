"""The training loop's options: bf16 autocast, channels-last, the weight average (EMA)."""

from __future__ import annotations

import pytest
import torch
from model_support import synthetic_scenes, tiny_net

from grasp_demo.training.loop import FitOptions, TrainError, autocast, fit, make_ema


def test_ema_ramps_up_and_averages_weights_and_batchnorm_statistics():
    net = tiny_net()
    ema = make_ema(net, decay=0.5)
    ema.update_parameters(net)  # the first update copies
    w0 = net.head.proj[0].weight.detach().clone()
    bn = next(m for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d))
    with torch.no_grad():
        net.head.proj[0].weight.add_(1.0)
        bn.running_mean.fill_(2.0)
    ema.update_parameters(net)  # n = 1: decay min(0.5, 2 / 11)
    k = 2 / 11
    assert torch.allclose(ema.module.head.proj[0].weight, w0 + (1 - k), atol=1e-6)
    ema_bn = next(m for m in ema.module.modules() if isinstance(m, torch.nn.BatchNorm2d))
    assert torch.allclose(ema_bn.running_mean, torch.full_like(ema_bn.running_mean, 2 * (1 - k)))
    assert not any(p.requires_grad for p in ema.module.parameters())


def test_unknown_precision_is_refused():
    with pytest.raises(TrainError, match="fp32"):
        autocast(torch.device("cpu"), "fp8")


def test_fit_in_bf16_with_a_weight_average_learns_and_keeps_the_average():
    train, val = synthetic_scenes(48), synthetic_scenes(12, seed=1)
    net = tiny_net(coords=True, head_max=True)
    opts = FitOptions(epochs=12, batch_size=8, lr=3e-3, eval_every=0, patience=100,
                      augment=None, progress_bar=False, precision="bf16", ema=0.8, log_raw=True)
    result = fit(net, train, val, opts)
    hist = result["history"]
    assert len(hist) == 12 and all("raw" in h for h in hist)
    assert result["best"]["valid_rate"] >= 0.75  # the label is a bright bar's row: easy
    assert hist[-1]["nll"] < hist[0]["nll"]
    conv = next(m for m in net.modules() if isinstance(m, torch.nn.Conv2d))
    assert conv.weight.is_contiguous(memory_format=torch.channels_last)
    from grasp_demo.training.evaluate import evaluate
    again = evaluate(net, val)  # fit left the best weight average in the net
    assert again["valid_rate"] == result["best"]["valid_rate"]


class _Interrupt(Exception):
    pass


@pytest.mark.parametrize("legacy, steps", [(False, None), (True, None), (False, 15)])
def test_a_resumed_fit_ends_where_an_uninterrupted_one_does(tmp_path, legacy, steps):
    """Interrupted mid-epoch, right after a validation, then resumed: the same weights, average
    and history as a run that went through, the interrupted epoch's trained batches skipped and
    the augmentation and dropout streams where they were. ``legacy``: a resume file written
    before the epoch's position and the random streams were kept (dropout off: its draws from
    the global stream are what such a file cannot restore). ``steps``: a run bounded by steps
    (the shipped command's kind), which ends mid-epoch 3."""
    from grasp_demo.checkpoint import read_checkpoint, save_checkpoint
    from grasp_demo.model.augment import AugmentConfig
    train, val = synthetic_scenes(48), synthetic_scenes(8, seed=1)
    dropout = 0.0 if legacy else 0.3

    def run(resume=None, stop_at=None):
        net = tiny_net(dropout=dropout)

        def callback(info):
            if info["step"] == stop_at:
                raise _Interrupt
        opts = FitOptions(epochs=3, steps=steps, batch_size=8, eval_every=4, patience=100,
                          ema=0.9, augment=AugmentConfig(), progress_bar=False, callback=callback)
        return net, fit(net, train, val, opts, resume_path=resume)

    net_a, whole = run(tmp_path / "whole.pt")  # 6 steps an epoch, validated at 4, 6, 8, 12, ...
    resume = tmp_path / "cut.pt"
    with pytest.raises(_Interrupt):
        run(resume, stop_at=9)  # the resume file is that of step 8, two batches into epoch 2
    r = read_checkpoint(resume)
    assert (r["resume"]["step"], r["resume"]["epoch"], r["resume"]["epoch_step"]) == (8, 1, 2)
    if legacy:
        del r["resume"]["epoch_step"], r["rng"]
        extra = {k: v for k, v in r.items() if k not in ("model", "config", "vocab")}
        net = tiny_net(dropout=dropout)
        net.load_state_dict(r["model"])
        save_checkpoint(resume, net, extra=extra)
    net_b, resumed = run(resume)
    assert resumed["steps"] == whole["steps"] == (steps or 18)
    strip = lambda h: [{k: v for k, v in m.items() if k != "elapsed_s"} for m in h]  # noqa: E731
    assert strip(resumed["history"]) == strip(whole["history"])
    a, b = net_a.state_dict(), net_b.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    last_a, last_b = read_checkpoint(tmp_path / "whole.pt"), read_checkpoint(resume)
    assert all(torch.equal(last_a["model"][k], last_b["model"][k]) for k in last_a["model"])


@pytest.fixture
def lrs(monkeypatch) -> list[float]:
    """The learning rate of every optimizer step taken while the test runs, in order."""
    seen: list[float] = []
    real_step = torch.optim.AdamW.step

    def step(self, *a, **k):
        seen.append(self.param_groups[0]["lr"])
        return real_step(self, *a, **k)
    monkeypatch.setattr(torch.optim.AdamW, "step", step)
    return seen


def test_fit_follows_the_chosen_schedule_down_to_its_floor(lrs):
    """``lr_schedule="linear", lr_floor=0``: the learning rate falls along a straight line to
    zero at the last step (the optimizer's own value, step by step), not along the cosine."""
    seen = lrs
    train, val = synthetic_scenes(40), synthetic_scenes(4, seed=1)
    for schedule in ("linear", "cosine"):
        seen.clear()
        fit(tiny_net(), train, val, FitOptions(epochs=2, batch_size=4, lr=1e-3, eval_every=0,
                                              augment=None, progress_bar=False,
                                              lr_schedule=schedule, lr_floor=0.0))
        assert len(seen) == 20 and seen[0] == pytest.approx(1e-4)  # warm-up from a tenth
        falls = [a - b for a, b in zip(seen[2:], seen[3:])]
        if schedule == "linear":  # equal steps down, the last one at 1/19 of the way from zero
            assert falls == pytest.approx([falls[0]] * len(falls))
            assert seen[-1] == pytest.approx(1e-3 * (1 - (19 / 20 - 0.03) / 0.97))
        else:  # the cosine falls slowly, then fast, then slowly
            assert falls[0] < falls[8] > falls[-1]


def test_keep_last_ends_with_the_final_average_not_the_best_validated(monkeypatch):
    """``keep="last"`` writes the weight average at the end of the schedule, with its own
    validation as "kept"; ``keep="best"`` the best validated one; any other value is refused."""
    import grasp_demo.training.loop as trainer
    from grasp_demo.training.evaluate import evaluate
    monkeypatch.setattr(trainer, "_better", lambda m, best: best is None)  # the first is best
    train, val = synthetic_scenes(32), synthetic_scenes(8, seed=1)
    nll = {}
    for keep in ("best", "last"):
        net = tiny_net()
        opts = FitOptions(epochs=6, batch_size=8, lr=3e-3, eval_every=0, patience=100,
                          augment=None, progress_bar=False, ema=0.5, keep=keep)
        result = fit(net, train, val, opts)
        hist = result["history"]
        assert len(hist) == 6 and result["best"] is hist[0]
        assert result["kept"] is (hist[0] if keep == "best" else hist[-1])
        nll[keep] = evaluate(net, val)["nll"]
        assert nll[keep] == pytest.approx(result["kept"]["nll"], abs=1e-5)
    assert nll["last"] < nll["best"] - 0.5  # six epochs apart: the two are different weights
    with pytest.raises(TrainError, match="keep must be one of best, last"):
        fit(tiny_net(), train, val, FitOptions(epochs=1, keep="final", progress_bar=False))


def test_a_fit_bounded_by_steps_ends_there_with_its_schedule_and_repeats_bit_for_bit(lrs):
    """``steps=13`` with 10 steps an epoch: 13 optimizer steps, the schedule down to its floor at
    the 13th (mid-epoch), a validation there; a second run gives the same weights."""
    seen = lrs
    train, val = synthetic_scenes(40), synthetic_scenes(4, seed=1)
    nets = []
    for _ in range(2):
        seen.clear()
        net = tiny_net()
        opts = FitOptions(epochs=1, steps=13, batch_size=4, lr=1e-3, eval_every=0,
                          augment=None, progress_bar=False, lr_schedule="linear", lr_floor=0.0)
        result = fit(net, train, val, opts)
        assert result["steps"] == 13 == len(seen) and result["epochs"] == 1  # one whole epoch
        assert result["history"][-1]["step"] == 13
        assert seen[-1] == pytest.approx(1e-3 * (1 - (12 / 13 - 0.03) / 0.97))
        nets.append(net.state_dict())
    assert all(torch.equal(nets[0][k], nets[1][k]) for k in nets[0])
    with pytest.raises(TrainError, match="steps must be at least 1"):
        fit(tiny_net(), train, val, FitOptions(steps=0, progress_bar=False))
