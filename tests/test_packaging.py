"""The wheel carries what an installed m3det needs: every preset and data table, loadable from the wheel alone."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

from m3det import config

REPO = Path(__file__).resolve().parent.parent


def _clean_copy(dst: Path) -> Path:
    """The checkout's tracked files only (no ``build/`` left by an earlier build, whose files a wheel would ship
    whatever the package data says), links kept as links."""
    listed = subprocess.run(["git", "-C", str(REPO), "ls-files", "-z"], check=True, capture_output=True).stdout
    for name in filter(None, listed.decode().split("\0")):
        src = REPO / name
        if not src.exists() and not src.is_symlink():
            continue  # deleted in the working tree, not yet committed
        (dst / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst / name, follow_symlinks=False)
    return dst


def test_a_built_wheel_holds_and_loads_every_preset(tmp_path):
    src = _clean_copy(tmp_path / "src")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(tmp_path / "dist"), str(src)], check=True, capture_output=True)
    (wheel,) = (tmp_path / "dist").glob("m3det-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    presets = sorted(p.name for p in config.PRESETS_DIR.glob("*.yaml"))
    assert {"vod.yaml", "tj4d.yaml", "synthetic.yaml", "demo.yaml", "ablations.yaml"} <= set(presets)
    assert {f"m3det/configs/{n}" for n in presets} <= names
    assert "m3det/data/vod_clips.json" in names
    zipfile.ZipFile(wheel).extractall(tmp_path / "site")
    # the unpacked wheel alone (first on the path, run from elsewhere) finds its presets inside itself
    code = ("import m3det, m3det.config as c; from m3det.engine import ablate, demo, bench_accuracy as b; "
            f"assert m3det.__file__.startswith({str(tmp_path / 'site')!r}), m3det.__file__; "
            "[c.load(n) for n in ('vod', 'tj4d', 'synthetic', 'tiny')]; ablate.load_tables(); "
            "demo.load_demo_config(None); b.load_accuracy_config(None); print('ok')")
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                          env={"PYTHONPATH": str(tmp_path / "site"), "PATH": ""})
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr
