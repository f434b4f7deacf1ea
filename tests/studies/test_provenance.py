"""Provenance: what produced a study, hashed and versioned so that a result can be traced."""

from __future__ import annotations

import hashlib
import json
import subprocess
from pathlib import Path

import numpy as np
import scipy

from studies.protocol import load_protocol
from studies.provenance import (
    code_version,
    file_sha256,
    operator_model_path,
    study_provenance,
    without_volatile,
)

REPO_ROOT = Path(__file__).resolve().parents[2]
PROTOCOL_FILE = REPO_ROOT / "studies" / "riso_2023" / "protocol.toml"


def test_the_shipped_protocol_is_hashed_from_its_file() -> None:
    prov = study_provenance(load_protocol(), ("human", "shared"))
    assert prov["protocol"]["name"] == "riso-2023"
    assert prov["protocol"]["source"] == "studies/riso_2023/protocol.toml"
    assert prov["protocol"]["sha256"] == hashlib.sha256(PROTOCOL_FILE.read_bytes()).hexdigest()
    assert prov["dependencies"]["numpy"] == np.__version__
    assert prov["dependencies"]["scipy"] == scipy.__version__
    assert set(prov["controller"]) == {"human", "shared"}
    assert prov["controller"]["human"]["alpha"] == 1.0
    json.dumps(prov, allow_nan=False)


def test_a_changed_protocol_file_changes_the_hash(tmp_path: Path) -> None:
    edited = tmp_path / "p.toml"
    edited.write_text(PROTOCOL_FILE.read_text().replace("beta = 100.0", "beta = 50.0"))
    a = study_provenance(load_protocol(), ("shared",))
    b = study_provenance(load_protocol(edited), ("shared",), protocol_ref=edited)
    assert a["protocol"]["sha256"] != b["protocol"]["sha256"]
    assert a["controller"]["shared"]["beta"] == 100.0
    assert b["controller"]["shared"]["beta"] == 50.0


def test_the_operator_model_file_the_protocol_names_is_hashed(tmp_path: Path) -> None:
    # A copy of the shipped model under another name: the hash must follow the file named.
    model = tmp_path / "operator.json"
    model.write_bytes((PROTOCOL_FILE.parent / "operator_model.json").read_bytes())
    protocol_file = tmp_path / "p.toml"
    text = PROTOCOL_FILE.read_text()
    assert 'operator_model = "operator_model.json"' in text
    protocol_file.write_text(
        text.replace('operator_model = "operator_model.json"', 'operator_model = "operator.json"')
    )
    protocol = load_protocol(protocol_file)
    assert operator_model_path(protocol, protocol_file, protocol_file.read_text()) == model
    prov = study_provenance(protocol, ("human",), protocol_ref=protocol_file)
    assert prov["operator_model"]["sha256"] == hashlib.sha256(model.read_bytes()).hexdigest()


def test_no_operator_model_and_missing_files_are_none(tmp_path: Path) -> None:
    bare = tmp_path / "p.toml"
    bare.write_text(PROTOCOL_FILE.read_text().replace("operator_model =", "# operator_model ="))
    protocol = load_protocol(bare)
    assert operator_model_path(protocol, bare, bare.read_text()) is None
    assert study_provenance(protocol, ("human",), protocol_ref=bare)["operator_model"] is None
    assert file_sha256(None) is None
    assert file_sha256(tmp_path / "absent.json") is None


def test_the_commit_is_this_checkouts() -> None:
    head = subprocess.run(
        ["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"], capture_output=True, text=True
    )
    code = code_version()
    if head.returncode != 0:
        assert code["git_commit"] is None and code["package_version"]
    else:
        assert code["git_commit"] == head.stdout.strip()
        assert isinstance(code["git_dirty"], bool)


def test_volatile_fields_are_left_out_of_comparisons() -> None:
    a = study_provenance(load_protocol(), ("human",))
    b = json.loads(json.dumps(a))
    b["recorded_at"] = "2000-01-01T00:00:00+00:00"
    b["code"]["git_commit"] = "0" * 40
    assert without_volatile(a) == without_volatile(b)
    assert "recorded_at" in a  # the originals are untouched
    b["protocol"]["sha256"] = "0" * 64
    assert without_volatile(a) != without_volatile(b)
