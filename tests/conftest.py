"""Shared test fixtures.

Real data fixtures live in the shared folder beside the repository (``../shared/fixtures``) or wherever
``M3DET_FIXTURES`` points. Tests that need them skip with a reason when they are absent, and fail instead
under CI (``CI=true``), so a CI run can never pass by skipping them.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _fixtures_root() -> Path | None:
    env = os.environ.get("M3DET_FIXTURES")
    candidates = [Path(env)] if env else []
    candidates += [REPO.parent / "shared" / "fixtures", REPO / "shared" / "fixtures"]
    for c in candidates:
        if (c / "vod_example").is_dir() or (c / "tj4d_sample").is_dir():
            return c
    return None


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    root = _fixtures_root()
    if root is None:
        msg = "real-data fixtures not found (set M3DET_FIXTURES or place ../shared/fixtures)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return root


@pytest.fixture(scope="session")
def vod_root(fixtures_dir: Path) -> Path:
    return fixtures_dir / "vod_example"


@pytest.fixture(scope="session")
def tj4d_root(fixtures_dir: Path) -> Path:
    return fixtures_dir / "tj4d_sample"


DEVKIT_MISSING = "the official VoD devkit (vod-tudelft + numba) is not installed"


@pytest.fixture(scope="session")
def has_devkit() -> bool:
    """Whether the official VoD devkit (vod-tudelft + numba) imports; under CI its absence fails the test."""
    from m3det.evaluation.devkit_oracle import devkit_available

    if not devkit_available() and os.environ.get("CI", "").lower() == "true":
        pytest.fail(DEVKIT_MISSING)
    return devkit_available()


@pytest.fixture(scope="session")
def devkit(has_devkit):
    """The official VoD devkit: the test is skipped without it (failed under CI)."""
    if not has_devkit:
        pytest.skip(DEVKIT_MISSING)


@pytest.fixture(scope="module")
def one_thread():
    """Run a module's tests with one torch thread (two threads are several times slower on a loaded 2-core box)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def dropped_car(tmp_path_factory):
    """One synthetic clip (8 frames) and its labels as detections with one near Car's line removed from frame 4:
    ``(data root, detection folder, frame id of the removed line, the removed line)``."""
    import shutil

    from m3det.data.synthetic.config import SynthConfig
    from m3det.data.synthetic.generate import generate

    root = tmp_path_factory.mktemp("dropped_car")
    generate(SynthConfig(clips=1, frames=8, seed=0, image_width=320, image_height=200), root / "d", overwrite=True)
    det = root / "det"
    shutil.copytree(root / "d" / "radar" / "training" / "label_2", det)
    fid = sorted(p.stem for p in det.glob("*.txt"))[4]
    lines = (det / f"{fid}.txt").read_text().splitlines()

    def near_car(line: str) -> bool:  # fields 11 and 13: camera x and z of the bottom centre
        f = line.split()
        return f[0] == "Car" and (float(f[11]) ** 2 + float(f[13]) ** 2) ** 0.5 < 40

    drop = next(i for i, ln in enumerate(lines) if near_car(ln))
    (det / f"{fid}.txt").write_text("".join(ln + "\n" for i, ln in enumerate(lines) if i != drop))
    return root / "d", det, fid, lines[drop]
