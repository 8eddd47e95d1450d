"""The weights manifest and the check that a local checkpoint file matches it.

``models/weights_manifest.json`` lists every supported checkpoint: file name, size,
licence, SHA-256 (``null`` where no published value was available), and the upstream
source. Nothing here downloads anything: adapters load from local files only, and a
missing or mismatching file raises a one-line error that names the file to download,
its source and its licence.

Pins
----
Where the manifest has no SHA-256, the first ``lexisg weights verify PATH`` of a file
records its digest and size in a local pin file (``$LEXISG_WEIGHTS_PINS``, default
``~/.config/lexisg/weights_pins.json``) and prints it for the manifest; from then on
every load with ``verify_checksum=True`` compares the file against that pin.

Command line::

    lexisg weights verify PATH [--name NAME]
    python -m models.weights list
    python -m models.weights check NAME PATH
    python -m models.weights hash PATH
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Dict, Optional

from models.errors import ChecksumMismatchError, MissingWeightsError, ModelSetupError

__all__ = [
    "MANIFEST_PATH",
    "WeightsEntry",
    "WeightsCheck",
    "load_manifest",
    "entry",
    "sha256_file",
    "check_weights",
    "require_weights",
    "pins_path",
    "verify_and_pin",
    "cli_command",
]

MANIFEST_PATH = Path(__file__).with_name("weights_manifest.json")
_CHUNK = 1 << 22


@dataclass(frozen=True)
class WeightsEntry:
    """One checkpoint of the manifest."""

    name: str
    file: Optional[str]
    size_bytes: Optional[int]
    sha256: Optional[str]
    sha256_prefix: Optional[str]
    licence: str
    source: str
    adapter: str
    companions: tuple[str, ...] = ()
    notes: Optional[str] = None
    #: Where ``sha256`` came from when the manifest had none (a local pin file).
    pinned_in: Optional[str] = None

    def download_hint(self) -> str:
        """``download <file> from <source> (licence: ...)``."""
        what = self.file or f"the {self.name} checkpoint"
        return f"download {what} from {self.source} (licence: {self.licence})"


@dataclass(frozen=True)
class WeightsCheck:
    """Result of :func:`check_weights` for a file that exists and did not mismatch.

    ``verified`` is True only when a full SHA-256 was recorded and matched; else
    ``unverified_reason`` says what could not be checked.
    """

    path: Path
    entry: WeightsEntry
    size_bytes: int
    sha256: Optional[str]
    verified: bool
    unverified_reason: Optional[str] = None


@lru_cache(maxsize=4)
def _read(path: str) -> Dict[str, Any]:
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def pins_path() -> Path:
    """The local pin file: ``$LEXISG_WEIGHTS_PINS`` or ``~/.config/lexisg/weights_pins.json``."""
    return Path(os.environ.get("LEXISG_WEIGHTS_PINS", "~/.config/lexisg/weights_pins.json")).expanduser()


def _read_pins(path: Path) -> Dict[str, Any]:
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text(encoding="utf-8")).get("pins", {})
    except (OSError, ValueError) as exc:
        raise ModelSetupError(f"weights pins: {path} is not a readable pin file ({exc}); delete or fix it") from None


def load_manifest(path: Path | str = MANIFEST_PATH, pins: Path | str | None = None) -> Dict[str, WeightsEntry]:
    """All entries of the manifest, by name, with local pins filling null SHA-256s.

    ``pins`` defaults to :func:`pins_path`; pass a path that does not exist to ignore pins.
    """
    data = _read(str(path))
    pin_file = pins_path() if pins is None else Path(pins)
    pinned = _read_pins(pin_file)
    out: Dict[str, WeightsEntry] = {}
    for name, raw in data["checkpoints"].items():
        pin = pinned.get(name, {}) if raw.get("sha256") is None else {}
        out[name] = WeightsEntry(
            name=name,
            file=raw.get("file"),
            size_bytes=raw.get("size_bytes") if raw.get("size_bytes") is not None else pin.get("size_bytes"),
            sha256=raw.get("sha256") or pin.get("sha256"),
            sha256_prefix=raw.get("sha256_prefix"),
            licence=raw["licence"],
            source=raw["source"],
            adapter=raw["adapter"],
            companions=tuple(raw.get("companions") or ()),
            notes=raw.get("notes"),
            pinned_in=str(pin_file) if pin.get("sha256") else None,
        )
    return out


def entry(name: str, manifest: Optional[Dict[str, WeightsEntry]] = None) -> WeightsEntry:
    """The manifest entry ``name`` (a :class:`ModelSetupError` lists the known names)."""
    manifest = load_manifest() if manifest is None else manifest
    if name not in manifest:
        raise ModelSetupError(
            f"weights: unknown checkpoint {name!r}; known: {', '.join(sorted(manifest))}"
        )
    return manifest[name]


def sha256_file(path: Path | str) -> str:
    """Hex SHA-256 of a file, read in 4 MiB chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(_CHUNK), b""):
            digest.update(chunk)
    return digest.hexdigest()


def check_weights(
    path: Path | str,
    name: str,
    *,
    verify_hash: bool = True,
    report_hash: bool = False,
    manifest: Optional[Dict[str, WeightsEntry]] = None,
) -> WeightsCheck:
    """Check that ``path`` is the manifest's checkpoint ``name``.

    The size is always compared where recorded. The file is hashed (which takes
    seconds per GB) when ``verify_hash`` and the manifest has a SHA-256 or prefix
    to compare with, or when ``report_hash`` asks for the digest anyway.

    Raises
    ------
    MissingWeightsError
        ``path`` does not exist (or is a folder without the expected file).
    ChecksumMismatchError
        The size, the SHA-256 or its recorded prefix differ from the manifest.

    Returns
    -------
    WeightsCheck
        With ``verified`` True only where a full SHA-256 was recorded and matched.
    """
    e = entry(name, manifest)
    p = Path(path).expanduser()
    if p.is_dir() and e.file:
        p = p / e.file
    if not p.is_file():
        raise MissingWeightsError(f"{name}: no checkpoint at {p}; {e.download_hint()}")
    size = p.stat().st_size
    if e.size_bytes is not None and size != e.size_bytes:
        raise ChecksumMismatchError(
            f"{name}: {p} has {size} bytes, {'a local pin' if e.pinned_in else 'the manifest'} says {e.size_bytes}; "
            f"the file is incomplete or another one: {e.download_hint()}"
        )
    known = bool(e.sha256 or e.sha256_prefix)
    digest = sha256_file(p) if (report_hash or (verify_hash and known)) else None
    said = f"the pin in {e.pinned_in} says" if e.pinned_in else "the manifest says"
    if digest is not None and e.sha256 is not None and digest != e.sha256.lower():
        raise ChecksumMismatchError(
            f"{name}: SHA-256 of {p} is {digest}, {said} {e.sha256}; "
            f"{e.download_hint()}"
        )
    if digest is not None and e.sha256_prefix and not digest.startswith(e.sha256_prefix.lower()):
        raise ChecksumMismatchError(
            f"{name}: SHA-256 of {p} starts {digest[:8]}, the file name's hash says "
            f"{e.sha256_prefix}; {e.download_hint()}"
        )
    if e.sha256 is not None and digest is not None:
        return WeightsCheck(p, e, size, digest, True)
    if e.sha256 is not None:
        return WeightsCheck(p, e, size, None, False, "hash check skipped (verify_hash=False)")
    reason = "no full SHA-256 recorded in the manifest"
    if e.sha256_prefix and digest is not None:
        reason += f" (8-hex prefix {e.sha256_prefix} matched)"
    return WeightsCheck(p, e, size, digest, False, reason)


def require_weights(path: Path | str | None, name: str, *, verify_hash: bool = True) -> Path:
    """:func:`check_weights`, returning the checkpoint path (``None`` counts as missing)."""
    if path is None:
        e = entry(name)
        raise MissingWeightsError(f"{name}: no weights path given; {e.download_hint()}")
    return check_weights(path, name, verify_hash=verify_hash).path


def _entry_for_file(path: Path, name: Optional[str], manifest: Dict[str, WeightsEntry]) -> str:
    if name is not None:
        entry(name, manifest)
        return name
    matches = [n for n, e in manifest.items() if e.file and e.file == path.name]
    if len(matches) == 1:
        return matches[0]
    if not matches:
        raise ModelSetupError(
            f"weights verify: {path.name} is no file name of the manifest; pass --name (one of {', '.join(sorted(manifest))})"
        )
    raise ModelSetupError(f"weights verify: {path.name} is the file of {', '.join(matches)}; pass --name")


def verify_and_pin(path: Path | str, name: Optional[str] = None, *, pins: Path | str | None = None) -> Dict[str, Any]:
    """Hash ``path``, check it against the manifest (or its pin), and pin it if neither has a digest.

    Returns ``{"name", "path", "size_bytes", "sha256", "state"}`` with ``state`` one of
    ``"verified"`` (manifest), ``"verified-pin"`` (earlier pin) or ``"pinned"`` (recorded now).
    """
    pin_file = pins_path() if pins is None else Path(pins)
    manifest = load_manifest(pins=pin_file)
    p = Path(path).expanduser()
    key = _entry_for_file(p, name, manifest)
    res = check_weights(p, key, report_hash=True, manifest=manifest)
    e = manifest[key]
    if e.sha256 is not None:
        state = "verified-pin" if e.pinned_in else "verified"
    else:
        data = {"pins": _read_pins(pin_file)}
        data["pins"][key] = {"sha256": res.sha256, "size_bytes": res.size_bytes, "file": str(res.path),
                             "pinned_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        pin_file.parent.mkdir(parents=True, exist_ok=True)
        tmp = pin_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        tmp.replace(pin_file)
        state = "pinned"
    return {"name": key, "path": str(res.path), "size_bytes": res.size_bytes, "sha256": res.sha256, "state": state}


def cli_command(action: str, path: str, name: Optional[str] = None) -> int:
    """``lexisg weights verify PATH [--name NAME]`` (registered as an entry point)."""
    if action != "verify":
        raise ModelSetupError(f"weights: unknown action {action!r}; use verify")
    out = verify_and_pin(path, name)
    said = {
        "verified": "matches the manifest",
        "verified-pin": "matches the pin recorded earlier",
        "pinned": f"pinned now in {pins_path()} (later loads check it)",
    }[out["state"]]
    print(f"{out['name']}: {out['path']}, {out['size_bytes']} bytes, sha256 {out['sha256']}: {said}")
    if out["state"] != "verified":
        print(f'to pin it in the manifest: "sha256": "{out["sha256"]}", "size_bytes": {out["size_bytes"]}')
    return 0


def _main(argv: list[str]) -> int:
    if argv[:1] == ["list"]:
        for e in load_manifest().values():
            print(f"{e.name}: {e.file} [{e.licence}] {e.source}")
        return 0
    if argv[:1] == ["hash"] and len(argv) == 2:
        print(sha256_file(argv[1]))
        return 0
    if argv[:1] == ["check"] and len(argv) == 3:
        try:
            res = check_weights(argv[2], argv[1], report_hash=True)
        except ModelSetupError as exc:
            print(exc)
            return 1
        state = "verified" if res.verified else f"not verified: {res.unverified_reason}"
        print(f"{res.path}: {res.size_bytes} bytes, sha256 {res.sha256} ({state})")
        return 0
    print(__doc__)
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_main(sys.argv[1:]))
