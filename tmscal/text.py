"""Text shown to users: one line, no control characters (a file name or a channel name can hold
anything, including terminal escape sequences)."""

from __future__ import annotations

import re

_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f\u2028\u2029]")


def printable(text) -> str:
    """``text`` with every control character but tab and newline written as ``\\xNN``."""
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}" if ord(m.group()) < 256 else f"\\u{ord(m.group()):04x}", str(text))


def one_line(text) -> str:
    """``text`` on one line: newlines become ``; ``, other control characters ``\\xNN``."""
    lines = [line.strip() for line in printable(text).replace("\t", " ").splitlines()]
    return "; ".join(line for line in lines if line)
