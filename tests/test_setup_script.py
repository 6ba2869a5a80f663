"""scripts/setup.sh takes the apt mirror for bookworm-backports from the machine's own apt sources
(apt_mirror, run here on made-up source folders; apt itself is never run)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

SETUP = Path(__file__).resolve().parents[1] / "scripts" / "setup.sh"
KEYRING = "/usr/share/keyrings/debian-archive-keyring.gpg"


def apt_mirror(apt: Path, suite: str = "bookworm") -> str:
    """What setup.sh's apt_mirror prints for the apt folder ``apt``."""
    function = re.search(r"^apt_mirror\(\) \{\n.*?^\}\n", SETUP.read_text(), re.S | re.M)
    assert function, "setup.sh defines apt_mirror"
    script = f'set -euo pipefail\n{function.group(0)}apt_mirror "$1" "$2"\n'
    run = subprocess.run(
        ["bash", "-c", script, "-", suite, str(apt)], capture_output=True, text=True, check=True
    )
    return run.stdout.strip()


def sources(tmp_path: Path, files: dict[str, str]) -> Path:
    apt = tmp_path / "apt"
    (apt / "sources.list.d").mkdir(parents=True)
    for name, text in files.items():
        (apt / name).write_text(text)
    return apt


DEB822 = f"""Types: deb
# http://snapshot.debian.org/archive/debian/20250520T000000Z
URIs: http://mirror.example.org/debian
Suites: bookworm bookworm-updates
Components: main
Signed-By: {KEYRING}

Types: deb
URIs: http://mirror.example.org/debian-security
Suites: bookworm-security
Components: main
"""


@pytest.mark.parametrize(
    "files, expected",
    [
        ({"sources.list.d/debian.sources": DEB822}, f"http://mirror.example.org/debian {KEYRING}"),
        # one-line format, with options and a keyring of its own; comments and deb-src are skipped
        (
            {
                "sources.list": "# deb http://old.example.org/debian bookworm main\n"
                "deb-src http://src.example.org/debian bookworm main\n"
                "deb [arch=amd64 signed-by=/etc/apt/keyrings/local.gpg] http://local.example.org/debian bookworm main\n"
            },
            "http://local.example.org/debian /etc/apt/keyrings/local.gpg",
        ),
        (
            {"sources.list.d/x.list": "deb http://plain.example.org/debian bookworm main contrib\n"},
            "http://plain.example.org/debian -",
        ),
        # a disabled source, a deb-src one and another suite serve nothing; an inline key is no keyring file
        (
            {
                "sources.list.d/a.sources": "Types: deb\nURIs: http://off.example.org/debian\nSuites: bookworm\n"
                "Enabled: no\n\nTypes: deb-src\nURIs: http://src.example.org/debian\nSuites: bookworm\n",
                "sources.list.d/b.sources": "Types: deb deb-src\nURIs: http://on.example.org/debian\n"
                "Suites: trixie bookworm\nSigned-By:\n -----BEGIN PGP PUBLIC KEY BLOCK-----\n .\n abc\n",
            },
            "http://on.example.org/debian -",
        ),
        # no source serves bookworm (only its security suite, a file apt does not read): no mirror
        (
            {
                "sources.list.d/debian.sources": DEB822.split("\n\n")[1],
                "sources.list.d/old.list.disabled": "deb http://x.example.org/debian bookworm main\n",
            },
            "",
        ),
        ({}, ""),
    ],
)
def test_the_mirror_comes_from_the_machines_own_sources(tmp_path, files, expected):
    assert apt_mirror(sources(tmp_path, files)) == expected


def test_no_mirror_stops_with_the_hint_and_no_address_of_its_own():
    text = SETUP.read_text()
    assert "deb.debian.org" not in text
    assert 'die "no apt source of this machine serves bookworm' in text and "$hint" in text
