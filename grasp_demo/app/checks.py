"""Checks of values that come from a form or an API call; each raises ValueError saying what to
send instead, so no bad value reaches SQLite (which would answer with an OverflowError) or the
database (a model version that does not exist)."""

from __future__ import annotations

import math
import unicodedata

MAX_ID = 2**31 - 1  # record, version, item and session ids all fit far below this


def whole_number(value, what: str, *, low: int = 1, high: int = MAX_ID) -> int:
    """``value`` (an int, an integral float or its text) as an int in ``low..high``."""
    text = str(value).strip() if value is not None else ""
    try:
        number = float(text) if not isinstance(value, int) else value
        if isinstance(number, float) and (not math.isfinite(number) or number != int(number)):
            raise ValueError
        number = int(number)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{what} {text[:40]!r} is not a whole number; give one from "
                         f"{low} to {high}") from None
    if not low <= number <= high:
        raise ValueError(f"{what} {number if abs(number) < 10**12 else text[:40]} is out of "
                         f"range; give a whole number from {low} to {high}")
    return number


def plain_name(value: str | None, what: str, max_len: int = 64) -> str:
    """A name shown to others: trimmed, 1..max_len characters, no control, format (bidi,
    zero-width) or other invisible characters, which can make one name look like another."""
    name = (value or "").strip()
    if not name:
        raise ValueError(f"{what} is empty; fill it in")
    bad = [c for c in name if not c.isprintable() or unicodedata.category(c) in ("Cf", "Co",
                                                                                 "Cn", "Zl", "Zp")]
    if len(name) > max_len or bad:
        shown = ", ".join(f"U+{ord(c):04X}" for c in dict.fromkeys(bad))
        raise ValueError(f"{what} must be at most {max_len} printable characters"
                         + (f" (it holds the invisible or control character(s) {shown})"
                            if bad else f" (it has {len(name)})"))
    return name
