"""Vendor the page's JavaScript (three.js) into ``service/web/static/vendor/`` at set-up, from the npm registry.

The page must work with no internet, so nothing is loaded from a CDN: ``make`` (and the Docker build) run
``python -m service.web.vendor``, which downloads one pinned npm tarball, checks it against the registry's
sha512 integrity string pinned here, and extracts the few files the page imports. Re-running is cheap: it
does nothing when the extracted files are already there for the pinned version.

Offline set-up: ``SCANFUSE_THREE_TARBALL=/path/to/three-<version>.tgz`` uses a tarball fetched elsewhere
(``npm pack three@<version>``); ``SCANFUSE_NPM_REGISTRY`` points at a registry mirror. Either way the
integrity check applies.
"""

from __future__ import annotations

import base64
import hashlib
import io
import os
import sys
import tarfile
import urllib.error
import urllib.request
from pathlib import Path

THREE_VERSION = "0.171.0"
# `npm view three@0.171.0 dist.integrity`
THREE_INTEGRITY = "sha512-Y/lAXPaKZPcEdkKjh0JOAHVv8OOnv/NDJqm0wjfCzyQmfKxV7zvkwsnBgPBKTzJHToSOhRGQAGbPJObT59B/PQ=="
# tarball member -> file under vendor/ (three.module.min.js imports ./three.core.min.js; OrbitControls imports
# the bare specifier 'three', which the page's import map resolves)
THREE_FILES = {
    "package/build/three.module.min.js": "three.module.min.js",
    "package/build/three.core.min.js": "three.core.min.js",
    "package/examples/jsm/controls/OrbitControls.js": "OrbitControls.js",
    "package/LICENSE": "three.LICENSE",
}
VENDOR_DIR = Path(__file__).with_name("static") / "vendor"
MARKER = "VERSION"


class VendorError(RuntimeError):
    """The page's JavaScript could not be fetched or did not match its pinned integrity."""


def is_vendored(folder: Path = VENDOR_DIR) -> bool:
    """Whether ``folder`` holds the pinned version's files."""
    marker = folder / MARKER
    return (
        marker.is_file()
        and marker.read_text().strip() == THREE_VERSION
        and all((folder / name).is_file() for name in THREE_FILES.values())
    )


def check_integrity(data: bytes, integrity: str = THREE_INTEGRITY) -> None:
    """Raise VendorError unless ``data`` matches an npm ``sha512-<base64>`` integrity string."""
    algorithm, _, expected = integrity.partition("-")
    digest = base64.b64encode(hashlib.new(algorithm, data).digest()).decode()
    if digest != expected:
        raise VendorError(f"three-{THREE_VERSION}.tgz does not match its pinned integrity {integrity} (got {digest})")


def fetch_tarball() -> bytes:
    """The pinned tarball's bytes, from ``SCANFUSE_THREE_TARBALL`` or the (mirror) registry."""
    local = os.environ.get("SCANFUSE_THREE_TARBALL")
    if local:
        path = Path(local)
        if not path.is_file():
            raise VendorError(f"SCANFUSE_THREE_TARBALL={local} is not a file")
        return path.read_bytes()
    registry = os.environ.get("SCANFUSE_NPM_REGISTRY", "https://registry.npmjs.org").rstrip("/")
    url = f"{registry}/three/-/three-{THREE_VERSION}.tgz"
    try:
        with urllib.request.urlopen(url, timeout=60) as response:
            data: bytes = response.read()
    except (urllib.error.URLError, TimeoutError, OSError) as exc:
        raise VendorError(
            f"could not download {url} ({exc}). Offline: fetch it elsewhere (`npm pack three@{THREE_VERSION}`) and "
            f"set SCANFUSE_THREE_TARBALL to its path, or set SCANFUSE_NPM_REGISTRY to a reachable mirror"
        ) from None
    return data


def extract(data: bytes, folder: Path) -> None:
    """Write the page's files from the tarball ``data`` into ``folder`` (the marker last)."""
    folder.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as archive:
        for member, name in THREE_FILES.items():
            try:
                source = archive.extractfile(member)
            except KeyError:
                source = None
            if source is None:
                raise VendorError(f"three-{THREE_VERSION}.tgz has no file {member}")
            temporary = folder / f".{name}.part"
            temporary.write_bytes(source.read())
            temporary.replace(folder / name)
    (folder / MARKER).write_text(THREE_VERSION + "\n")


def vendor(folder: Path = VENDOR_DIR) -> bool:
    """Fetch, check and extract three.js into ``folder`` unless already there; True when it did."""
    if is_vendored(folder):
        return False
    data = fetch_tarball()
    check_integrity(data)
    extract(data, folder)
    return True


def main() -> int:
    try:
        if vendor():
            sys.stdout.write(f"scanfuse set-up: vendored three.js {THREE_VERSION} into {VENDOR_DIR}\n")
    except VendorError as exc:
        sys.stderr.write(f"scanfuse set-up: {exc}\n")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
