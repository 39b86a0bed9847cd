"""Should a retrained version replace its parent? The recommendation shown to the admin.

It reads the scene-by-scene evidence of ``training.regression`` on the regression set (what the
model knew) and on the held-out corrections (what it should learn): their right answers, and the
probability each version gives the annotators' answers.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from ..training.regression import CHECK_EVERY, CONFIDENT_P, Likelier, Paired

MAX_LOSS = 0.005  # a regression-set loss the admin may accept without a confirmation


@dataclass(frozen=True)
class Decision:
    """The recommendation shown to the admin, and whether promoting needs a confirmation."""

    promote: bool
    reason: str
    needs_confirm: bool

    def to_dict(self) -> dict:
        return asdict(self)


def _line(name: str, p: Paired) -> str:
    part = "" if p.scored is None else (
        f"; the new model scored on {p.scored} of them: those the old answered with p < "
        f"{CONFIDENT_P}, and 1 in {CHECK_EVERY} of the rest, where it changed none")
    return (f"{name}: {p.old_valid:.3f} -> {p.new_valid:.3f} on {p.n} scenes "
            f"({p.only_new} right only by the new, {p.only_old} only by the old, p = {p.p:.3g}"
            f"{part})")


def _likelier_line(q: Likelier) -> str:
    return (f"the annotators' answers to the held-out corrections: geometric mean probability "
            f"{q.old_p:.3f} -> {q.new_p:.3f} (more probable by the new on {q.higher_new}, by "
            f"the old on {q.higher_old}, signed-rank p = {q.p:.3g})")


def _gain(corrections: Paired | None, likelier: Likelier | None) -> str | None:
    """Why the new version is better on the held-out corrections, or None when it is not. A
    few dozen corrections rarely make a gain significant (the docs measure it), so the point
    estimate decides and the reason says whether the gain is significant."""
    if corrections is None:
        return None
    if corrections.only_new > corrections.only_old:
        sure = "significantly " if corrections.significantly_better else ""
        return f"{sure}more held-out corrections answered right"
    if corrections.only_new == corrections.only_old and likelier is not None \
            and likelier.new_p > likelier.old_p and likelier.higher_new > likelier.higher_old:
        sure = "significantly" if likelier.significantly_better else "though not significantly"
        return (f"as many held-out corrections answered right, and the annotators' answers "
                f"more probable, on average and on most of them ({sure})")
    return None


def decide(regression: Paired, corrections: Paired | None,
           likelier: Likelier | None = None) -> Decision:
    """Promote when the new version does not forget (no significant loss and at most
    ``MAX_LOSS`` on the regression set) and does better on the held-out corrections: answers
    more of them right, or as many and gives the annotators' answers more probability, on
    average and on most of them (few corrections rarely split on right answers)."""
    reg = _line("regression set", regression)
    cor = _line("held-out corrections", corrections) if corrections else \
        "no held-out corrections (save more: every 5th is held out)"
    if likelier is not None:
        cor += f"; {_likelier_line(likelier)}"
    loss = regression.old_valid - regression.new_valid
    if regression.significantly_worse:
        return Decision(False, f"do not promote: it is significantly worse on what the model "
                               f"knew. {reg}; {cor}", needs_confirm=True)
    if loss > MAX_LOSS:
        return Decision(False, f"do not promote: it loses {loss:.3f} on the regression set "
                               f"(more than {MAX_LOSS}). {reg}; {cor}", needs_confirm=False)
    gain = _gain(corrections, likelier)
    if gain is None:
        return Decision(False, f"no gain shown: it answers no more held-out corrections right, "
                               f"nor makes the annotators' answers more probable. "
                               f"{reg}; {cor}", needs_confirm=False)
    return Decision(True, f"promote: {gain}, and no loss on what the model knew. {cor}; {reg}",
                    needs_confirm=False)


LIKELIER_ROW = "corrections: p of the answer"


def comparison_rows(pairs: dict[str, Paired], likelier: Likelier | None = None) -> list[list]:
    """Rows of the admin's table: set, scenes, old, new, scenes better by old / by new, p. The
    valid rate's rows count right answers; the probability's row, which gives the answer more."""
    rows = [[name, p.n, f"{p.old_valid:.3f}", f"{p.new_valid:.3f}", p.only_old, p.only_new,
             f"{p.p:.3g}"] for name, p in pairs.items()]
    if likelier is not None:
        rows.append([LIKELIER_ROW, likelier.n, f"{likelier.old_p:.3f}", f"{likelier.new_p:.3f}",
                     likelier.higher_old, likelier.higher_new, f"{likelier.p:.3g}"])
    return rows


COMPARISON_COLUMNS = ["set", "scenes", "old", "new", "better by old", "better by new", "p"]
