"""Vendoring the live page's JavaScript: the pinned tarball's integrity check, extraction, and what the page imports."""

from __future__ import annotations

import base64
import hashlib
import io
import re
import tarfile
from pathlib import Path

import pytest

from service.web import vendor
from service.web.vendor import THREE_FILES, VendorError, check_integrity, extract, is_vendored


def tarball(members: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as archive:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            archive.addfile(info, io.BytesIO(data))
    return buffer.getvalue()


def test_a_tarball_is_checked_against_the_pinned_integrity() -> None:
    data = b"not the three.js tarball"
    with pytest.raises(VendorError, match=f"three-{vendor.THREE_VERSION}.tgz does not match"):
        check_integrity(data)
    integrity = "sha512-" + base64.b64encode(hashlib.sha512(data).digest()).decode()
    check_integrity(data, integrity)  # the same bytes with their own digest pass


def test_extract_writes_the_page_files_and_the_marker_last(tmp_path: Path) -> None:
    members = {member: f"// {member}".encode() for member in THREE_FILES}
    folder = tmp_path / "vendor"
    assert not is_vendored(folder)
    extract(tarball(members), folder)
    assert is_vendored(folder)
    for member, name in THREE_FILES.items():
        assert (folder / name).read_bytes() == members[member]
    (folder / "VERSION").write_text("0.0.1\n")  # another version's files are not taken for the pinned one
    assert not is_vendored(folder)

    incomplete = {m: b"x" for m in list(THREE_FILES)[:-1]}
    with pytest.raises(VendorError, match="has no file"):
        extract(tarball(incomplete), tmp_path / "other")
    assert not is_vendored(tmp_path / "other")


def test_an_offline_tarball_path_that_is_missing_is_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    missing = tmp_path / "three.tgz"
    monkeypatch.setenv("SCANFUSE_THREE_TARBALL", str(missing))
    with pytest.raises(VendorError, match=f"SCANFUSE_THREE_TARBALL={missing} is not a file"):
        vendor.fetch_tarball()


def test_the_page_imports_exactly_what_the_set_up_vendored() -> None:
    static = Path(vendor.__file__).with_name("static")
    page = (static / "index.html").read_text()
    imports = re.search(r'<script type="importmap">\s*(\{.*?\})\s*</script>', page, re.S)
    assert imports is not None
    assert '"three": "/static/vendor/three.module.min.js"' in imports.group(1)
    assert is_vendored(vendor.VENDOR_DIR), "make setup vendors three.js: run `python -m service.web.vendor`"
    script = (static / "app.js").read_text()
    for specifier in re.findall(r"from '([^']+)'", script):
        if specifier.startswith("three/addons/"):
            assert (vendor.VENDOR_DIR / specifier.removeprefix("three/addons/")).is_file(), specifier
        else:
            assert specifier == "three"
