"""fine_tune's recipe parts: focus on the examples the parent misses, and weight blending."""

from __future__ import annotations

import pytest
import torch
from app_support import make_checkpoint
from model_support import synthetic_scenes

from grasp_demo.checkpoint import load_checkpoint
from grasp_demo.training.evaluate import predict_scenes
from grasp_demo.training.fine_tune import FineTuneOptions, blend_into, fine_tune


def _net() -> torch.nn.Module:
    return torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))


def test_blend_mixes_parameters_and_running_statistics_but_not_counters() -> None:
    torch.manual_seed(0)
    a, b = _net(), _net()
    a.train()(torch.randn(8, 3))  # a's running statistics and batch counter move
    before = {k: v.clone() for k, v in a.state_dict().items()}
    blend_into(a, b, 0.25)
    for name, t in a.state_dict().items():
        if t.is_floating_point():
            assert torch.allclose(t, 0.25 * before[name] + 0.75 * b.state_dict()[name]), name
        else:
            assert torch.equal(t, before[name]), name  # num_batches_tracked stays a's


@pytest.mark.parametrize("bad", [{"blend": 0.0}, {"blend": 1.5}, {"focus": -1}])
def test_out_of_range_recipe_knobs_are_refused(bad) -> None:
    with pytest.raises(ValueError):
        FineTuneOptions(**bad).check()


def test_focus_repeats_only_the_examples_the_parent_answers_otherwise(tmp_path) -> None:
    parent = make_checkpoint(tmp_path / "p.pt")
    scenes = synthetic_scenes(6)
    answers = predict_scenes(load_checkpoint(parent).model, scenes, mirror=True).preds
    # three examples labelled with the parent's own answer, three with a different one
    labels = [answers[i] if i < 3 else ["reach:top", "close:power"]
              if answers[i] != ["reach:top", "close:power"] else ["fail"] for i in range(6)]
    examples = [(scenes.views[i].numpy(), labels[i]) for i in range(6)]
    opts = FineTuneOptions(n_replay=0, n_val=2, epochs=1, batch_size=1, repeat=1, focus=2,
                           blend=0.5)
    path, metrics = fine_tune(parent, examples, out=tmp_path / "ft.pt", options=opts)
    assert metrics["missed_before"] == 3
    assert metrics["steps"] == 6 + 3 * 2  # every example once, the missed ones twice more
    assert load_checkpoint(path).data_recipe["options"]["blend"] == 0.5


def test_train_top_keeps_the_lower_stages_and_moves_the_rest(tmp_path) -> None:
    parent = make_checkpoint(tmp_path / "p.pt")
    scenes = synthetic_scenes(4)
    examples = [(scenes.views[i].numpy(), ["reach:top", "close:power"]) for i in range(4)]
    opts = FineTuneOptions(n_replay=0, n_val=2, epochs=1, batch_size=2, repeat=1, blend=1.0,
                           train="top", freeze_bn=True, lr=1e-2)
    path, _ = fine_tune(parent, examples, out=tmp_path / "top.pt", options=opts)
    old, new = (load_checkpoint(p).model.state_dict() for p in (parent, path))
    convs = sorted({int(k.split(".")[1]) for k in old if k.startswith("backbone.")
                    and k.endswith(".weight") and old[k].dim() == 4})
    lower = [k for k in old if k.startswith("color.") or any(
        k.startswith(f"backbone.{i}.") for i in range(convs[-1]))]
    assert lower and all(torch.equal(old[k], new[k]) for k in lower)
    assert not torch.equal(old["decoder.out.weight"], new["decoder.out.weight"])
    assert not torch.equal(old[f"backbone.{convs[-1]}.weight"], new[f"backbone.{convs[-1]}.weight"])


def test_distillation_is_the_kl_to_the_teacher_on_the_marked_scenes_only(tmp_path) -> None:
    from grasp_demo.training.loop import distill_loss

    student = load_checkpoint(make_checkpoint(tmp_path / "s.pt")).model.eval()
    b = synthetic_scenes(4).batch(torch.arange(4))
    inputs = (b.views, b.mask, b.targets)
    logits, _ = student(*inputs)
    every, none = torch.ones(4, dtype=torch.bool), torch.zeros(4, dtype=torch.bool)
    same = distill_loss(student, inputs, None, logits, every)
    assert float(same.detach()) == pytest.approx(0, abs=1e-5)
    teacher = load_checkpoint(make_checkpoint(tmp_path / "s.pt")).model.eval()
    with torch.no_grad():
        for p in teacher.decoder.parameters():
            p.add_(0.5 * torch.randn_like(p))
    kd = distill_loss(teacher, inputs, None, logits, every)
    assert float(kd.detach()) > 0.01 and kd.requires_grad  # it trains the student, not the teacher
    assert float(distill_loss(teacher, inputs, None, logits, none).detach()) == 0.0
    half = torch.tensor([True, True, False, False])
    parts = [distill_loss(teacher, inputs, None, logits, m) for m in (half, ~half)]
    # a sum over the scenes
    assert float(sum(parts).detach()) == pytest.approx(float(kd.detach()), rel=1e-5)


def test_a_distilled_fine_tune_runs_the_teacher_on_the_replay(tmp_path, monkeypatch) -> None:
    import grasp_demo.training.loop as loop

    marked = []
    real = loop.distill_loss

    def spy(teacher, inputs, streams, logits, scenes):
        marked.append(scenes.clone())
        return real(teacher, inputs, streams, logits, scenes)
    monkeypatch.setattr(loop, "distill_loss", spy)
    parent = make_checkpoint(tmp_path / "p.pt")
    scenes = synthetic_scenes(3)
    examples = [(scenes.views[i].numpy(), ["reach:top", "close:power"]) for i in range(3)]
    opts = FineTuneOptions(n_replay=5, n_val=2, epochs=1, batch_size=8, repeat=1, distill=1.0)
    fine_tune(parent, examples, out=tmp_path / "kd.pt", options=opts)
    assert len(marked) == 1 and int(marked[0].sum()) == 5  # the 5 replay scenes, not the 3


def test_the_same_fine_tune_gives_the_same_weights(tmp_path) -> None:
    """Bounded by steps, not by the clock, and drawing no global random numbers (a model without
    dropout): the same job gives the same weights, whatever ran in the process before."""
    from grasp_demo.checkpoint import save_checkpoint
    from grasp_demo.model import GraspNet, GraspNetConfig

    torch.manual_seed(0)
    cfg = GraspNetConfig(backbone="tiny", image_size=32, embed_dim=16, hidden_dim=32,
                         color_hidden=4, dropout=0.0)
    parent = save_checkpoint(tmp_path / "p.pt", GraspNet(cfg))
    scenes = synthetic_scenes(4)
    examples = [(scenes.views[i].numpy(), ["reach:top", "close:power"]) for i in range(4)]
    weights = []
    for k in range(2):
        torch.manual_seed(100 + k)  # another global random state each time
        path, _ = fine_tune(parent, examples, out=tmp_path / f"ft{k}.pt",
                            options=FineTuneOptions(epochs=1, n_replay=8, n_val=2))
        weights.append(load_checkpoint(path).model.state_dict())
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
