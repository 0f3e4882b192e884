"""Reading JSON that came from a file (a dataset's transforms, results files) as data.

``json.loads`` keeps the last of two equal keys without a word, so a hand-edited file can
say two things about one frame, and it recurses once per nesting level, so a file of ten
thousand ``[`` raises a bare ``RecursionError``. Both are refused here, naming the file.
"""

from __future__ import annotations

import json
import re
from itertools import accumulate
from pathlib import Path
from typing import Any

from avatarkit.errors import AvatarkitError
from avatarkit.safe_io.files import require_file

#: Nesting a dataset or results file may have; transforms files are four levels deep.
MAX_DEPTH = 64


def loads(text: str, where: str) -> Any:
    """The value ``text`` holds.

    Args:
        text: the JSON text.
        where: the file, for messages.

    Raises:
        AvatarkitError: not valid JSON, a key given twice in one object, or nesting past
            :data:`MAX_DEPTH`.
    """
    depth = _depth(text)
    if depth > MAX_DEPTH:
        raise AvatarkitError(f"{where}: nests {depth} levels deep, more than the {MAX_DEPTH} a dataset or results file has")

    def unique(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        seen: dict[str, Any] = {}
        for key, value in pairs:
            if key in seen:
                raise AvatarkitError(f"{where}: key {key!r} appears twice in one object; which one is meant is unclear")
            seen[key] = value
        return seen

    try:
        return json.loads(text, object_pairs_hook=unique)
    except json.JSONDecodeError as exc:
        raise AvatarkitError(f"{where}: not valid JSON ({exc})") from None


def load(path: Path, what: str = "JSON file") -> Any:
    """The value the JSON file ``path`` holds (a regular file, UTF-8)."""
    require_file(path, what)
    try:
        text = Path(path).read_text()
    except UnicodeDecodeError as exc:
        raise AvatarkitError(f"{path}: not valid JSON (not UTF-8 text: {exc.reason} at byte {exc.start})") from None
    return loads(text, str(path))


def _depth(text: str) -> int:
    """The deepest nesting of ``[`` and ``{`` outside strings."""
    brackets = _NOT_BRACKET.sub("", _STRING.sub('""', text))
    return max(accumulate(1 if ch in "[{" else -1 for ch in brackets), default=0)


_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')
_NOT_BRACKET = re.compile(r"[^\[\]{}]+")
