"""The weights manifest and the local-file check (no torch needed)."""

from __future__ import annotations

import hashlib
import importlib
import json
import re

import pytest

from models.errors import ChecksumMismatchError, MissingWeightsError, ModelSetupError
from models.weights import (
    MANIFEST_PATH,
    WeightsEntry,
    _main,
    check_weights,
    entry,
    load_manifest,
    require_weights,
    sha256_file,
)


def test_manifest_entries_are_complete_and_never_guessed():
    raw = json.loads(MANIFEST_PATH.read_text())["checkpoints"]
    manifest = load_manifest()
    assert set(manifest) == set(raw) and len(manifest) >= 9
    for name, e in manifest.items():
        assert e.licence and e.source.startswith("https://"), name
        assert e.sha256 is None or re.fullmatch(r"[0-9a-f]{64}", e.sha256), name
        assert e.sha256_prefix is None or re.fullmatch(r"[0-9a-f]{8}", e.sha256_prefix), name
        assert e.size_bytes is None or e.size_bytes > 0, name
        # A torch.hub-style name embeds the first hex digits of the file's SHA-256.
        if e.sha256_prefix:
            assert e.file and f"-{e.sha256_prefix}." in e.file, name
        importlib.import_module(e.adapter)  # every entry names a real adapter module
    # The two MapAnything checkpoints differ in licence, which the errors must say.
    assert "NC" in manifest["mapanything"].licence
    assert manifest["mapanything-apache"].licence == "Apache-2.0"


def _manifest(tmp_path, **fields):
    base = dict(name="toy", file="toy.bin", size_bytes=None, sha256=None, sha256_prefix=None,
                licence="MIT", source="https://example.org/toy", adapter="models.weights")
    base.update(fields)
    return {"toy": WeightsEntry(**base)}


def test_check_matches_size_and_sha256(tmp_path):
    f = tmp_path / "toy.bin"
    f.write_bytes(b"abc" * 1000)
    digest = hashlib.sha256(b"abc" * 1000).hexdigest()
    assert sha256_file(f) == digest
    ok = check_weights(f, "toy", manifest=_manifest(tmp_path, size_bytes=3000, sha256=digest))
    assert ok.verified and ok.sha256 == digest and ok.size_bytes == 3000
    skipped = check_weights(f, "toy", verify_hash=False, manifest=_manifest(tmp_path, sha256="0" * 64))
    assert not skipped.verified and "skipped" in skipped.unverified_reason
    # A folder holding the file is accepted too.
    assert check_weights(tmp_path, "toy", manifest=_manifest(tmp_path, sha256=digest)).path == f


def test_wrong_checksum_and_size_say_what_to_do(tmp_path):
    f = tmp_path / "toy.bin"
    f.write_bytes(b"abc")
    with pytest.raises(ChecksumMismatchError) as err:
        check_weights(f, "toy", manifest=_manifest(tmp_path, sha256="0" * 64))
    msg = str(err.value)
    assert "SHA-256" in msg and "https://example.org/toy" in msg and "licence: MIT" in msg
    assert "\n" not in msg
    with pytest.raises(ChecksumMismatchError, match="has 3 bytes, the manifest says 4"):
        check_weights(f, "toy", manifest=_manifest(tmp_path, size_bytes=4))


def test_unknown_hash_is_reported_as_unverified(tmp_path):
    f = tmp_path / "toy.bin"
    f.write_bytes(b"xyz")
    res = check_weights(f, "toy", manifest=_manifest(tmp_path))
    assert not res.verified and "no full SHA-256" in res.unverified_reason
    assert res.sha256 is None  # nothing to compare: not hashed unless asked
    res = check_weights(f, "toy", report_hash=True, manifest=_manifest(tmp_path))
    assert res.sha256 == hashlib.sha256(b"xyz").hexdigest() and not res.verified


def test_real_entry_with_prefix_rejects_a_wrong_file(tmp_path):
    f = tmp_path / entry("dinotxt-vitl16").file
    f.write_bytes(b"definitely not the dino.txt head")
    with pytest.raises(ChecksumMismatchError) as err:
        require_weights(f, "dinotxt-vitl16")
    assert "a442d8f5" in str(err.value) and "DINOv3 License" in str(err.value)


def test_missing_file_names_download_and_licence(tmp_path):
    with pytest.raises(MissingWeightsError) as err:
        require_weights(tmp_path / "nope.safetensors", "mapanything-apache")
    msg = str(err.value)
    assert "download model.safetensors from https://huggingface.co/facebook/map-anything-apache" in msg
    assert "(licence: Apache-2.0)" in msg and "\n" not in msg
    with pytest.raises(MissingWeightsError, match="no weights path given"):
        require_weights(None, "sam2.1-hiera-large")
    with pytest.raises(ModelSetupError, match="unknown checkpoint 'nope'"):
        entry("nope")


def test_command_line(tmp_path, capsys):
    f = tmp_path / "x.bin"
    f.write_bytes(b"123")
    assert _main(["hash", str(f)]) == 0
    assert capsys.readouterr().out.strip() == hashlib.sha256(b"123").hexdigest()
    assert _main(["check", "vggt-1b", str(tmp_path / "missing.pt")]) == 1
    assert "facebook/VGGT-1B" in capsys.readouterr().out
    assert _main(["list"]) == 0
    assert "sam2.1_hiera_large.pt" in capsys.readouterr().out


def test_verify_pins_an_unrecorded_checksum_and_later_loads_check_it(tmp_path, monkeypatch, capsys):
    from models.weights import cli_command, verify_and_pin

    pins = tmp_path / "pins.json"
    monkeypatch.setenv("LEXISG_WEIGHTS_PINS", str(pins))
    f = tmp_path / "sam2.1_hiera_large.pt"
    f.write_bytes(b"weights v1")
    digest = hashlib.sha256(b"weights v1").hexdigest()
    assert cli_command("verify", str(f)) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"sam2.1-hiera-large: {f}, 10 bytes, sha256 {digest}: pinned now in {pins} (later loads check it)"
    assert out[1] == f'to pin it in the manifest: "sha256": "{digest}", "size_bytes": 10'
    assert json.loads(pins.read_text())["pins"]["sam2.1-hiera-large"]["sha256"] == digest
    assert check_weights(f, "sam2.1-hiera-large").verified  # a load checks the pin now
    assert verify_and_pin(f)["state"] == "verified-pin"
    f.write_bytes(b"weights v2")
    with pytest.raises(ChecksumMismatchError, match=f"the pin in {re.escape(str(pins))} says {digest}"):
        require_weights(f, "sam2.1-hiera-large")
    # Ambiguous or unknown file names need --name.
    ma = tmp_path / "model.safetensors"
    ma.write_bytes(b"x")
    with pytest.raises(ModelSetupError, match="mapanything, mapanything-apache; pass --name"):
        verify_and_pin(ma)
    assert verify_and_pin(ma, "mapanything-apache")["state"] == "pinned"


def test_lexisg_weights_verify_command(tmp_path, monkeypatch, capsys):
    from lexisg_jax import cli
    from lexisg_jax.cli import weights as weights_command
    from models.weights import cli_command

    monkeypatch.setenv("LEXISG_WEIGHTS_PINS", str(tmp_path / "pins.json"))
    monkeypatch.setattr(weights_command, "_command_entry", lambda name: cli_command)
    f = tmp_path / "groundingdino_swint_ogc.pth"
    f.write_bytes(b"gd")
    assert cli.main(["weights", "verify", str(f)]) == 0
    assert hashlib.sha256(b"gd").hexdigest() in capsys.readouterr().out
    assert cli.main(["weights", "verify", str(tmp_path / "nothing.pth")]) == 2
    assert "nothing.pth is no file name of the manifest" in capsys.readouterr().err


def test_weights_command_is_registered_for_the_cli():
    import tomllib
    from pathlib import Path

    meta = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
    target = meta["project"]["entry-points"]["lexisg_jax.commands"]["weights"]
    module, func = target.split(":")
    assert callable(getattr(importlib.import_module(module), func))
