"""Constants of the GraspWorld task (``shared/spec/graspworld.md``), defined once.

Every other module takes the vocabulary, the strategies and the label constants from here.
"""

from __future__ import annotations

from dataclasses import dataclass

MIN_VIEWS, MAX_VIEWS = 1, 12  # §3: every component accepts 1..12 views of a scene

# §1 Vocabulary. Order matters: ids are positions in this tuple.
PAD, BOS, EOS = "<pad>", "<bos>", "<eos>"
SPECIAL_TOKENS: tuple[str, ...] = (PAD, BOS, EOS)
PRIMITIVES: tuple[str, ...] = (
    "reach:top", "reach:side", "slide:edge", "slide:wall", "flip",
    "edge-grasp", "close:power", "close:pinch", "fail",
)
MEANINGS: dict[str, str] = {
    "reach:top": "approach from above until the hand touches the object or the table",
    "reach:side": "approach from the side, palm facing the object",
    "slide:edge": "slide the object over the table towards the table's edge until it overhangs",
    "slide:wall": "slide the object against the wall",
    "flip": "press down one end of a long flat object so the other end pivots up",
    "edge-grasp": "grasp the overhanging part, thumb below and fingers above",
    "close:power": "close the whole hand around the object (power / wrap grasp)",
    "close:pinch": "close into a precision grasp between thumb and fingers",
    "fail": "there is no strategy for this hand and this object",
}
MAX_PRIMITIVES = 8  # a sequence holds at most this many primitive tokens

# The seven strategies, in the order of §1 (the order breaks ties for the canonical strategy).
STRATEGIES: dict[str, tuple[str, ...]] = {
    "TOP": ("reach:top", "close:power"),
    "PINCH": ("reach:top", "close:pinch"),
    "SIDE": ("reach:side", "close:power"),
    "EDGE": ("reach:top", "slide:edge", "edge-grasp"),
    "WALL": ("reach:top", "slide:wall", "close:power"),
    "FLIP": ("reach:top", "flip", "close:pinch"),
    "FAIL": ("reach:top", "fail"),
}
STRATEGY_ORDER: tuple[str, ...] = tuple(STRATEGIES)


def seq_key(tokens: tuple[str, ...] | list[str]) -> str:
    """A sequence as the manifest writes it: tokens joined by one space."""
    return " ".join(tokens)


def sequence_problem(tokens: list[str] | tuple[str, ...], what: str) -> str | None:
    """What is wrong with a primitive-token sequence (empty, unknown tokens, too long), or None.

    One check for every reader of sequences (datasets, annotator corrections); each caller raises
    its own error type with this message.
    """
    if not tokens:
        return f"{what} is empty"
    unknown = [t for t in tokens if t not in PRIMITIVES]
    if unknown:
        return f"{what} has unknown token(s) {unknown}; use only: {', '.join(PRIMITIVES)}"
    if len(tokens) > MAX_PRIMITIVES:
        return f"{what} has {len(tokens)} steps; at most {MAX_PRIMITIVES} are allowed"
    return None


def strategy_name(tokens: tuple[str, ...] | list[str]) -> str | None:
    """The name of a known strategy, or None for any other sequence."""
    t = tuple(tokens)
    for name, seq in STRATEGIES.items():
        if seq == t:
            return name
    return None


@dataclass(frozen=True)
class LabelConstants:
    """§4 constants (metres)."""

    A: float = 0.11
    H: float = 0.03
    SMALL: float = 0.05
    TALL: float = 0.12
    RATIO: float = 1.5
    LOW: float = 0.06
    D: float = 0.20
    FLIP_L: float = 0.08


K = LabelConstants()

# §2 Ranges that any training or evaluation set stays within (inclusive).
RANGES: dict[str, tuple[float, float]] = {
    "h": (0.003, 0.35),
    "w": (0.01, 0.35),
    "l": (0.025, 0.35),
    "e": (0.02, 0.30),
    "g": (0.02, 0.30),
}
