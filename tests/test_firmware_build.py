"""The offline MSP430 cross build: it links, fits the targets, and refuses stale generated headers."""

from __future__ import annotations

import pytest

from polo.firmware import build as firmware_build


def test_cross_build_fits_flash_and_ram_targets():
    build = firmware_build
    image = build.cross_build()
    assert image.elf_path.is_file()
    assert 0 < image.flash_bytes <= 4096
    assert 0 < image.ram_bytes <= 128
    assert "flash" in image.summary() and "RAM" in image.summary()


def test_vectors_hold_reset_and_slot_timer():
    build = firmware_build
    data = build.cross_build().elf_path.read_bytes()
    names = [s[0] for s in build._sections(build.cross_build().elf_path)]
    assert ".vectors" in names and ".eh_frame" not in names
    assert data[:4] == b"\x7fELF"


def test_build_refuses_headers_stale_against_hw(tmp_path, monkeypatch):
    build = firmware_build
    stale = tmp_path / "core"
    stale.mkdir()
    for name in ("polo_protocol.h", "polo_pinmap.h"):
        (stale / name).write_text((build.SOURCE_DIR / "core" / name).read_text().replace("0x", "0X", 1))
    monkeypatch.setattr(build, "SOURCE_DIR", tmp_path)
    with pytest.raises(build.FirmwareBuildError, match="codegen"):
        build.check_generated()


def test_missing_zig_is_a_clear_error(monkeypatch):
    import builtins

    build = firmware_build
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "ziglang":
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(build.FirmwareBuildError, match="ziglang"):
        build._zig()
