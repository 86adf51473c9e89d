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


def _module_name(path: Path) -> str:
    """``estimator/core/geometry.py`` -> ``estimator.core.geometry`` (a package: its name)."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _absolute(module: str | None, level: int, importer: str, is_package: bool) -> str:
    """The absolute name of ``from <level dots><module> import …`` in module ``importer``."""
    if level == 0:
        return module or ""
    base = importer.split(".") if is_package else importer.split(".")[:-1]
    base = base[: len(base) - (level - 1)] if level > 1 else base
    return ".".join([*base, module] if module else base)


def _imports_in(source: str, importer: str, *, is_package: bool = False) -> set[str]:
    """Every module named by the imports of ``source`` (relative ones made absolute; for
    ``from X import a`` also ``X.a``, which may be a module)."""
    tree = ast.parse(source)
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(node.module, node.level, importer, is_package)
            if base:
                names.add(base)
            if node.level:  # ``from .. import runtime``: the names may be modules
                names.update(f"{base}.{a.name}" if base else a.name for a in node.names)
    return names


def _imports(path: Path) -> set[str]:
    return _imports_in(path.read_text(), _module_name(path), is_package=path.name == "__init__.py")


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def test_there_is_code_to_check() -> None:
    assert len(_modules()) > 15


def test_relative_imports_are_seen() -> None:
    """A relative import that crosses a boundary is caught like an absolute one."""
    core = _imports_in("from .. import runtime\nfrom ..wire import x\n", "estimator.core.dekf")
    assert {"estimator.runtime", "estimator.wire"} <= core
    assert "estimator.core.frames" in _imports_in("from .frames import a", "estimator.core.dekf")
    pkg = _imports_in("from . import tracker", "estimator.core", is_package=True)
    assert "estimator.core.tracker" in pkg
    sim = _imports_in("from ...estimator import runtime", "vehicle_sim.core.world")
    assert "estimator.runtime" in sim
    # and the rules reject them
    assert _violations("estimator/core/dekf.py", core)
    assert _violations("vehicle_sim/core/world.py", sim)
    up = _imports_in("from ..gcs import monitor", "estimator.cli")
    assert _violations("estimator/cli.py", up)
    assert not _violations(
        "estimator/core/dekf.py", _imports_in("from . import frames", "estimator.core.dekf")
    )


def _violations(rel: str, imports: set[str]) -> list[str]:
    """The boundary rules broken by a module at ``rel`` (e.g. ``estimator/cli.py``)."""
    package = rel.split("/")[0]
    roots = {name.split(".")[0] for name in imports}
    found: list[str] = []
    if package == "estimator" and roots & {"vehicle_sim", "gcs"}:
        found.append(f"{rel} imports {sorted(roots & {'vehicle_sim', 'gcs'})}")
    if package == "vehicle_sim":
        for name in sorted(imports):
            allowed = name.startswith("estimator.core") or name in ESTIMATOR_PROTOCOL
            if name.split(".")[0] == "estimator" and not allowed:
                found.append(f"{rel} imports estimator runtime module {name}")
        if "gcs" in roots:
            found.append(f"{rel} imports gcs")
    if "/core/" in rel:
        bad = roots & IMPURE
        if bad:
            found.append(f"pure core module {rel} imports {sorted(bad)}")
        outside = sorted(n for n in imports if n.startswith("estimator.")
                         and not n.startswith("estimator.core"))  # fmt: skip
        if outside:
            found.append(f"{rel} imports outside the core: {outside}")
    return found


@pytest.mark.parametrize("path", _modules(), ids=_rel)
def test_import_rules(path: Path) -> None:
    assert not _violations(_rel(path), _imports(path))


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


# gcs.cli imports the subcommand modules (lazily, through its COMMANDS table); they take the
# parser and the exit codes from gcs.cli_base, below them, and never import gcs.cli back.
GCS_CLI_IMPORTERS = {"gcs/cli.py", "gcs/__main__.py"}


def _imports_gcs_cli(source: str, importer: str, *, is_package: bool = False) -> bool:
    """Whether ``source`` imports ``gcs.cli`` in any form (``import gcs.cli``, ``from gcs.cli
    import x``, ``from gcs import cli``, relative forms, inside a function too)."""
    names = _imports_in(source, importer, is_package=is_package)
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module == "gcs":
            names.update(f"gcs.{alias.name}" for alias in node.names)
    return any(name == "gcs.cli" or name.startswith("gcs.cli.") for name in names)


def test_no_gcs_module_but_the_entry_points_imports_gcs_cli() -> None:
    offenders = [
        _rel(p)
        for p in sorted((ROOT / "gcs").rglob("*.py"))
        if _rel(p) not in GCS_CLI_IMPORTERS
        and _imports_gcs_cli(p.read_text(), _module_name(p), is_package=p.name == "__init__.py")
    ]
    assert offenders == []


def test_an_import_of_gcs_cli_is_caught() -> None:
    """Control: every form of the import is seen; gcs.cli_base and siblings are not it."""
    late = "def _standalone() -> None:\n    from gcs.cli import OneLineParser\n"
    for source in (late, "import gcs.cli\n", "from gcs import cli\n", "from . import cli\n",
                   "from .cli import main\n"):  # fmt: skip
        assert _imports_gcs_cli(source, "gcs.monitor"), source
    fine = "from gcs.cli_base import EXIT_OK\nfrom gcs import commands\nfrom . import fleet_args\n"
    assert not _imports_gcs_cli(fine, "gcs.monitor")
    entry = ROOT / "gcs" / "__main__.py"  # an allowed importer, seen by the same check
    assert _imports_gcs_cli(entry.read_text(), _module_name(entry))
