"""Numbers in the text files of the public datasets (DROW's csv, JRDB's json and txt).

Stamps are written as decimal seconds; a float64 holds a Unix time to about 0.2 us only,
so stamps are read digit by digit into integer nanoseconds and written the same way.
"""

from __future__ import annotations

import math
import re

NS = 1_000_000_000

_DECIMAL = re.compile(r"^\s*([+-]?)(\d+)(?:\.(\d*))?\s*$")


def seconds_to_ns(text: str) -> int:
    """Decimal seconds ("1464170838.4136") -> int ns, exact to the ns; ValueError otherwise."""
    match = _DECIMAL.match(text)
    if match is None:
        value = float(text)  # exponent forms ("1.46e9"): as exact as the float is
        if not math.isfinite(value):
            raise ValueError(f"stamp {text.strip()!r} is not finite")
        return round(value * NS)
    sign, whole, fraction = match.groups()
    digits = (fraction or "")[:9].ljust(9, "0")
    ns = int(whole) * NS + int(digits)
    return -ns if sign == "-" else ns


def ns_to_seconds(stamp_ns: int) -> str:
    """int ns -> decimal seconds with all nine digits, so that ``seconds_to_ns`` inverts it."""
    sign = "-" if stamp_ns < 0 else ""
    sec, nsec = divmod(abs(stamp_ns), NS)
    return f"{sign}{sec}.{nsec:09d}"


def seconds_value_to_ns(value: object) -> int:
    """A JSON number (or numeric string) of seconds -> int ns; ValueError for anything else."""
    if isinstance(value, bool) or not isinstance(value, int | float | str):
        raise ValueError(f"stamp {value!r} is not a number of seconds")
    if isinstance(value, str):
        return seconds_to_ns(value)
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"stamp {value!r} is not finite")
    # repr is the shortest text that reads back as this float: parse it digit by digit.
    return seconds_to_ns(repr(value)) if isinstance(value, float) else int(value) * NS
