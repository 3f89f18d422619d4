"""Text that is safe to print: user-supplied tokens (column names, values, paths) may hold
control characters (``\\x1b[2J`` clears a terminal) or be kilobytes long."""

from __future__ import annotations

import re

__all__ = ["safe", "safe_lines", "safe_message"]

#: Longest token (a run without whitespace) shown whole; longer ones are cut with an ellipsis.
MAX_TOKEN = 80

_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f\u2028\u2029\u200b-\u200f\u202a-\u202e\u2066-\u2069]")


def _escape(match: re.Match) -> str:
    ch = match.group(0)
    code = ord(ch)
    return f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}"


def _cut(token: str, limit: int) -> str:
    if len(token) <= limit:
        return token
    keep = limit - 12
    return f"{token[:keep]}…{token[-10:]}"


def safe(value, limit: int = MAX_TOKEN) -> str:
    """``str(value)`` with non-printable characters escaped (``\\x1b``, ``\\t`` and newlines
    included) and cut to ``limit`` characters with an ellipsis."""
    text = _CONTROL.sub(_escape, str(value)).replace("\t", "\\t").replace("\n", "\\n")
    return _cut(text, limit)


def safe_message(text, limit: int = MAX_TOKEN * 3) -> str:
    """A whole message made safe: control characters escaped (newlines become spaces, the
    message stays one paragraph), every whitespace-free token longer than ``limit`` cut."""
    text = " ".join(str(text).split())
    text = _CONTROL.sub(_escape, text)
    return " ".join(_cut(tok, limit) for tok in text.split(" "))


def safe_lines(text) -> str:
    """Printed text of many lines (a report) made safe: the line structure kept, every other
    control character (escape sequences, carriage returns, tabs) escaped, nothing cut."""
    return "\n".join(_CONTROL.sub(_escape, line).replace("\t", "\\t") for line in str(text).split("\n"))
