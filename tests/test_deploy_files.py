"""Deployment files and docs that stay true: the systemd units verify, and no doc links outside the repository."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNITS = sorted((ROOT / "deploy" / "systemd").glob("*.service"))
DOCS = [ROOT / "README.md", *sorted(ROOT.glob("docs/**/*.md")), *sorted(ROOT.glob("deploy/**/*.md"))]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
PARENT_PATH = re.compile(r"`(\.\./[^`\s]*)`")
"""A path in backticks that climbs out of the document's folder, as the docs name files."""


def test_there_is_a_unit_for_one_computer_and_for_each_of_two() -> None:
    assert [unit.name for unit in UNITS] == ["armscale-arm.service", "armscale-main.service", "armscale.service"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_the_systemd_units_pass_systemd_analyze_verify(tmp_path: Path) -> None:
    """Verified as installed: the armscale command and working directory moved to this checkout's."""
    armscale = Path(sys.executable).parent / "armscale"
    for unit in UNITS:
        text = unit.read_text().replace("/opt/armscale/.venv/bin/armscale", str(armscale))
        (tmp_path / unit.name).write_text(text.replace("WorkingDirectory=/opt/armscale", f"WorkingDirectory={ROOT}"))
    proc = subprocess.run(["systemd-analyze", "verify", *sorted(str(p) for p in tmp_path.iterdir())],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and not proc.stderr.strip(), proc.stderr


def _local_links(doc: Path) -> list[str]:
    text = doc.read_text()
    targets = LINK.findall(text) + PARENT_PATH.findall(text)
    return [t for t in targets if not re.match(r"^[a-z][a-z0-9+.-]*:", t) and not t.startswith("#")]


def test_every_local_link_in_the_docs_stays_inside_the_repository_and_exists() -> None:
    for doc in DOCS:
        for target in _local_links(doc):
            path = (doc.parent / target.split("#")[0]).resolve()
            assert path.is_relative_to(ROOT), f"{doc.relative_to(ROOT)} links outside the repository: {target}"
            assert path.exists(), f"{doc.relative_to(ROOT)} links to a missing file: {target}"


def test_the_link_check_catches_a_link_out_of_the_repository(tmp_path: Path) -> None:
    doc = tmp_path / "doc.md"
    doc.write_text("See [the design](../shared/DESIGN.md), ![fig](../shared/x.png), `../shared/paper.tex` and "
                   "[web](https://zenoh.io).\n")
    assert _local_links(doc) == ["../shared/DESIGN.md", "../shared/x.png", "../shared/paper.tex"]
