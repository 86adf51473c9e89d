"""Import boundaries of the architecture (docs/design.md §1), checked on the source, not by
convention.

- estimator imports neither vehicle_sim nor gcs;
- vehicle_sim imports only estimator's pure core and its protocol modules (wire, peer_bus);
- anything under a ``core/`` folder imports no I/O, clocks, threads, pymavlink or zenoh;
- pymavlink appears in one adapter module per package, zenoh in one module of the project.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("estimator", "vehicle_sim", "gcs")
IMPURE = {"socket", "time", "threading", "asyncio", "pymavlink", "zenoh", "logging", "select",
          "subprocess", "multiprocessing", "datetime"}  # fmt: skip
ESTIMATOR_PROTOCOL = {"estimator.wire", "estimator.peer_bus"}


def _modules() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def test_there_is_code_to_check() -> None:
    assert len(_modules()) > 15


@pytest.mark.parametrize("path", _modules(), ids=_rel)
def test_import_rules(path: Path) -> None:
    package = _rel(path).split("/")[0]
    imports = _imports(path)
    roots = {name.split(".")[0] for name in imports}
    if package == "estimator":
        assert not roots & {"vehicle_sim", "gcs"}, f"{_rel(path)} imports {roots}"
    if package == "vehicle_sim":
        for name in imports:
            if name.split(".")[0] == "estimator":
                ok = name.startswith("estimator.core") or name in ESTIMATOR_PROTOCOL
                assert ok, f"{_rel(path)} imports estimator runtime module {name}"
        assert "gcs" not in roots, f"{_rel(path)} imports gcs"
    if "/core/" in _rel(path):
        bad = roots & IMPURE
        assert not bad, f"pure core module {_rel(path)} imports {sorted(bad)}"
        assert not any(n.startswith("estimator.") and not n.startswith("estimator.core")
                       for n in imports), f"{_rel(path)} imports outside the core"  # fmt: skip


def test_one_zenoh_module_and_one_pymavlink_adapter_per_package() -> None:
    zenoh_users = [_rel(p) for p in _modules() if "zenoh" in {n.split(".")[0] for n in _imports(p)}]
    assert zenoh_users in ([], ["estimator/peer_bus.py"]), zenoh_users
    for package in PACKAGES:
        users = [
            _rel(p)
            for p in (ROOT / package).rglob("*.py")
            if "pymavlink" in {n.split(".")[0] for n in _imports(p)}
        ]
        assert len(users) <= 1, f"pymavlink imported by several {package} modules: {users}"
