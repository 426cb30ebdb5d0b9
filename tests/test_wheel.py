"""The built wheel works on its own: installed into a clean virtual environment, outside the checkout."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def source_copy(dest: Path) -> Path:
    """The checkout's files as git sees them, so no stale build folder can leak into the wheel."""
    names = subprocess.check_output(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                                    text=True).splitlines()
    for name in names:
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    return dest


def test_wheel_installs_and_runs(tmp_path: Path) -> None:
    dist = tmp_path / "dist"
    src = source_copy(tmp_path / "src")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist), str(src)],
        check=True, timeout=300,
    )
    wheel = next(dist.glob("polo_locator-*.whl"))
    env_dir = tmp_path / "env"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    site = Path(subprocess.check_output(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], text=True).strip())
    # The third-party dependencies come from the test's own environment; a .pth in a .pth-listed folder is not
    # executed, so the checkout's editable install stays invisible and only the wheel provides `polo`.
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q", str(wheel)],
                   check=True, timeout=300)
    probe = (
        "import json, polo, polo.sdr, polo.calibration, polo.hw\n"
        "from polo.array import load_array\n"
        "a = load_array(); b = load_array('strong-coupling')\n"
        "from polo.sdr.emulator.board import FirmwareCore\n"
        "FirmwareCore()\n"
        "print(json.dumps({'file': polo.__file__, 'n': a.count, 'strong': b.name}))\n"
    )
    out = subprocess.run([str(python), "-c", probe], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert str(ROOT) not in info["file"] and info["n"] == 11
    polo = env_dir / "bin" / "polo"
    run = subprocess.run([str(polo), "eval", "far", "--scene", "outdoor", "--points", "3", "--json"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout)["n"] == 3
