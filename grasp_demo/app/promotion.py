"""Should a retrained version replace its parent? The recommendation shown to the admin.

It reads the scene-by-scene evidence of ``training.regression`` on the regression set (what the
model knew) and on the held-out corrections (what it should learn).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from ..training.regression import Paired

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
    return (f"{name}: {p.old_valid:.3f} -> {p.new_valid:.3f} on {p.n} scenes "
            f"({p.only_new} right only by the new, {p.only_old} only by the old, p = {p.p:.3g})")


def decide(regression: Paired, corrections: Paired | None) -> Decision:
    """Promote when the new version does not forget (no significant loss and at most
    ``MAX_LOSS`` on the regression set) and does better on the held-out corrections."""
    reg = _line("regression set", regression)
    cor = _line("held-out corrections", corrections) if corrections else \
        "no held-out corrections (save more: every 5th is held out)"
    loss = regression.old_valid - regression.new_valid
    if regression.significantly_worse:
        return Decision(False, f"do not promote: it is significantly worse on what the model "
                               f"knew. {reg}; {cor}", needs_confirm=True)
    if loss > MAX_LOSS:
        return Decision(False, f"do not promote: it loses {loss:.3f} on the regression set "
                               f"(more than {MAX_LOSS}). {reg}; {cor}", needs_confirm=False)
    if corrections is None or corrections.only_new <= corrections.only_old:
        return Decision(False, f"no gain shown: it does not answer more held-out corrections "
                               f"right. {reg}; {cor}", needs_confirm=False)
    sure = "significantly " if corrections.significantly_better else ""
    return Decision(True, f"promote: {sure}better on the held-out corrections and no loss on "
                          f"what the model knew. {cor}; {reg}", needs_confirm=False)


def comparison_rows(pairs: dict[str, Paired]) -> list[list]:
    """Rows of the admin's table: set, scenes, old, new, right only by old / by new, p."""
    return [[name, p.n, f"{p.old_valid:.3f}", f"{p.new_valid:.3f}", p.only_old, p.only_new,
             f"{p.p:.3g}"] for name, p in pairs.items()]


COMPARISON_COLUMNS = ["set", "scenes", "old valid", "new valid", "right only by old",
                      "right only by new", "sign test p"]
