"""hw/codegen.py: the committed generated files are exactly what the definitions produce."""

from __future__ import annotations

from pathlib import Path

import pytest

from polo.hw import codegen

ROOT = Path(__file__).resolve().parents[1]


def test_generated_files_are_up_to_date():
    stale = [str(p.relative_to(ROOT)) for p, text in codegen.outputs(ROOT, codegen.load()).items()
             if not p.exists() or p.read_text() != text]
    assert not stale, f"regenerate with: python hw/codegen.py ({stale})"


def test_check_mode_reports_nothing_stale(capsys):
    assert codegen.main(["--check", "--root", str(ROOT)]) == 0
    assert capsys.readouterr().out == ""


def test_python_constants_match_the_definition():
    from polo.link import constants

    d = codegen.load()
    assert constants.DEFINITION_HASH == d.definition_hash
    assert constants.MAX_ELEMENTS == len(d.elements)
    assert constants.Command.CONFIGURE == d.protocol["commands"]["configure"]


def _pinmap_variant(tmp_path: Path, old: str, new: str) -> Path:
    text = codegen.PINMAP_PATH.read_text()
    assert old in text
    path = tmp_path / "pinmap.toml"
    path.write_text(text.replace(old, new))
    return path


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ('2 = "P2.1"', '2 = "P2.0"', "used twice"),
        ('3 = "P2.2"', '3 = "P1.1"', "used twice"),
        ('rxd = "P1.1"', 'rxd = "P1.6"', "used twice|USCI_A0"),
        ('4 = "P2.3"', '4 = "P3.3"', "not a port line"),
        ('5 = "P2.4"', '55 = "P2.4"', "numbered 1..N"),
    ],
)
def test_inconsistent_pin_maps_are_refused(tmp_path, old, new, message):
    with pytest.raises(codegen.DefinitionError, match=message):
        codegen.load(pinmap_path=_pinmap_variant(tmp_path, old, new))


def test_definition_hash_changes_with_either_file():
    base = codegen.definition_hash(b"a", b"b")
    assert base != codegen.definition_hash(b"a", b"c") != codegen.definition_hash(b"x", b"b")
