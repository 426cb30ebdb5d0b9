"""The one JSON Lines walk (`polo.protocol.json_lines`): blanks skipped, line numbers kept, one line per error."""

from __future__ import annotations

import pytest

from polo.errors import PoloError
from polo.protocol.json_lines import json_objects


def test_objects_come_with_their_line_numbers_and_blanks_are_skipped() -> None:
    lines = ['{"a": 1}\n', "\n", "   \n", '{"b": [2, 3]}\n']
    assert list(json_objects(lines, "f.jsonl", "hint")) == [(1, {"a": 1}), (4, {"b": [2, 3]})]


@pytest.mark.parametrize("bad, needle", [("{not json", "line 2 is not JSON"), ("[1, 2]", "line 2 is not a JSON object"),
                                         ('"text"', "line 2 is not a JSON object")])
def test_a_bad_line_is_one_line_naming_the_file_the_line_and_the_hint(bad: str, needle: str) -> None:
    walk = json_objects(['{"a": 1}', bad, '{"never": "read"}'], "run.jsonl", "give what polo run writes")
    assert next(walk) == (1, {"a": 1})
    with pytest.raises(PoloError) as info:
        next(walk)
    message = str(info.value)
    assert message.startswith(f"run.jsonl: {needle}") and message.endswith("; give what polo run writes")
    assert "\n" not in message
