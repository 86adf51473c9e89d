"""The documents match the product: docs/cli.md is the parsers, every relative link resolves,
the README stays a front door."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCUMENTS = sorted(
    [ROOT / "README.md", *(ROOT / "docs").glob("*.md"), *(ROOT / "docs").glob("*/*.md")]
)
README_MAX_BYTES = 12_500
#: Pages written on other branches: a link to one is accepted while the file is not there yet.
#: Delete this set once they are merged.
WRITTEN_ELSEWHERE: set[Path] = set()  # pages another change writes (none now)
_FENCE = re.compile(r"^```.*?^```", re.MULTILINE | re.DOTALL)
_CODE = re.compile(r"`[^`\n]*`")
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_HTML = re.compile(r"""(?:src|href)=["']([^"']+)["']""")


def _gen_cli() -> ModuleType:
    spec = importlib.util.spec_from_file_location("gen_cli", ROOT / "docs" / "gen_cli.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("gen_cli", module)
    spec.loader.exec_module(module)
    return module


def test_cli_reference_is_up_to_date() -> None:
    gen = _gen_cli()
    text = gen.render()
    for program in ("hullwatch-gcs", "hullwatch-sim", "hullwatch-companion"):
        assert f"## `{program}`" in text
    assert "### `hullwatch-gcs batch`" in text and "`--paper`" in text
    current = (ROOT / "docs" / "cli.md").read_text() if (ROOT / "docs" / "cli.md").exists() else ""
    assert current == text, f"docs/cli.md is out of date with the parsers: run {gen.REGENERATE}"


def _links(path: Path) -> list[str]:
    text = _CODE.sub("", _FENCE.sub("", path.read_text()))
    return _LINK.findall(text) + _HTML.findall(text)


def _relative(target: str) -> bool:
    return not re.match(r"^[a-z][a-z0-9+.-]*:", target) and not target.startswith("#")


def test_there_are_documents_and_links() -> None:
    assert ROOT / "README.md" in DOCUMENTS and len(DOCUMENTS) >= 5
    assert sum(len(_links(p)) for p in DOCUMENTS) >= 20
    protocol = ROOT / "docs" / "protocol.md"
    wrong = ["no-such-file.md", "design.md#no-such-heading", "#no-such-heading"]
    assert _links_missing(protocol, [*wrong, "design.md#5-zenoh-contract", "#mavlink"]) == wrong
    assert _slug("Metric definitions (`metrics.json`)") == "metric-definitions-metricsjson"


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = heading.strip().lower().replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = _FENCE.sub("", path.read_text())
    return {_slug(m) for m in re.findall(r"^#{1,6}\s+(.+?)\s*#*$", text, re.MULTILINE)}


def _links_missing(path: Path, targets: list[str]) -> list[str]:
    missing = []
    for target in targets:
        if not _relative(target) and not target.startswith("#"):
            continue
        file, _, anchor = target.partition("#")
        file = file.split("?", 1)[0]
        resolved = (path.parent / file).resolve() if file else path.resolve()
        if resolved in WRITTEN_ELSEWHERE and not resolved.exists():
            continue
        exists = resolved.exists()
        checkable = exists and bool(anchor) and resolved.suffix == ".md"
        if not exists or (checkable and anchor not in _anchors(resolved)):
            missing.append(target)
    return missing


@pytest.mark.parametrize("path", DOCUMENTS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_resolves(path: Path) -> None:
    assert _links_missing(path, _links(path)) == []


def test_readme_is_a_front_door() -> None:
    readme = ROOT / "README.md"
    size = len(readme.read_bytes())
    assert size <= README_MAX_BYTES, f"README.md is {size} bytes; move detail into docs/"
    text = readme.read_text()
    assert "make demo" in text and "make test" in text


@pytest.mark.parametrize("path", DOCUMENTS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_documents_speak_of_the_product(path: Path) -> None:
    text = path.read_text()
    assert "/work/" not in text
    assert re.search(r"\bissue\s*#?\d", text, re.IGNORECASE) is None
