"""Every package names its public API in ``__all__``: what its ``__init__`` defines or re-exports, or, where the
``__init__`` holds only a docstring by design (the modules are imported by name), its public submodules."""

from __future__ import annotations

import importlib
import pkgutil
from types import ModuleType

import pytest

import polo
import polo.calibration
import polo.firmware
import polo.hw
import polo.sdr

ROOTS = (polo, polo.sdr, polo.calibration, polo.hw, polo.firmware)


def _packages() -> list[str]:
    names: set[str] = set()
    for root in ROOTS:
        names.add(root.__name__)
        names.update(info.name for info in pkgutil.walk_packages(root.__path__, f"{root.__name__}.") if info.ispkg)
    return sorted(names)


def _submodules(package: ModuleType) -> list[str]:
    return sorted(info.name for info in pkgutil.iter_modules(package.__path__) if not info.name.startswith("_"))


@pytest.mark.parametrize("name", _packages())
def test_each_package_lists_its_public_names(name: str) -> None:
    package = importlib.import_module(name)
    listed = getattr(package, "__all__", None)
    assert listed is not None, f"{name} has no __all__"
    submodules = _submodules(package)
    # Defined or re-exported here: constants, and what the package's own modules define (not what it imports).
    own = sorted(k for k, v in vars(package).items()
                 if (k == "__version__" or not k.startswith("_")) and not isinstance(v, ModuleType)
                 and (k.isupper() or k == "__version__" or getattr(v, "__module__", "").startswith(name)))
    if own:
        assert sorted(listed) == own, f"{name}.__all__ misses or names too much"
    else:
        assert list(listed) == submodules, f"{name}.__all__ must list its public submodules: {submodules}"
