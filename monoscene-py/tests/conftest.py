"""What the package's tests share: the repository's files, the binaries cargo built, and the
checkpoints they write."""

import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
NYU = ROOT / "monoscene-data" / "tests" / "fixtures" / "NYUtest"
IMAGE = NYU / "NYU0001_0000_color.jpg"
SCAN = NYU / "NYU0001_0000.bin"


def target_dir() -> pathlib.Path:
    """Where `cargo test --release` put the binaries (`$MONOSCENE_TARGET`, default
    target/release)."""
    return pathlib.Path(os.environ.get("MONOSCENE_TARGET", ROOT / "target" / "release"))


def fixtures():
    """The reference fixtures (`$MONOSCENE_FIXTURES`, default ../shared/reference), or None."""
    d = pathlib.Path(os.environ.get("MONOSCENE_FIXTURES", ROOT.parent / "shared" / "reference"))
    return d if d.is_dir() else None


def need_fixtures():
    d = fixtures()
    if d is None:
        msg = "SKIPPED LOUDLY: no reference fixtures ($MONOSCENE_FIXTURES)"
        print(msg, file=sys.stderr)
        pytest.skip(msg)
    return d


def built(name: str) -> pathlib.Path:
    """A binary of the workspace's release build; a missing one fails (CI builds them)."""
    p = target_dir() / name
    assert p.exists(), f"{p} is missing: run `cargo test --release --workspace` first"
    return p


def synthetic_checkpoint(kind: str, path: pathlib.Path) -> pathlib.Path:
    subprocess.run([str(built("examples/synthetic_checkpoint")), kind, str(path)], check=True,
                   stdout=subprocess.DEVNULL)
    return path


@pytest.fixture(scope="session")
def small_ckpt(tmp_path_factory):
    """The NYUv2 network on B0 with 8 features and the reference's synthetic weights."""
    return synthetic_checkpoint("nyu-small", tmp_path_factory.mktemp("ck") / "small.safetensors")


@pytest.fixture(scope="session")
def full_ckpt(tmp_path_factory):
    """The official NYUv2 network (B7, 299 M parameters) with the synthetic weights."""
    return synthetic_checkpoint("nyu", tmp_path_factory.mktemp("ck") / "nyu.safetensors")
