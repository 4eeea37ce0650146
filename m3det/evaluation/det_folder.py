"""Folders of KITTI detection files that m3det writes (``eval --out``, ``infer``, ``track --continuation``, a run's
``val_detections``), without ever losing a file it did not write.

Each such folder holds a manifest, :data:`MANIFEST`, naming the detection files m3det wrote there. A rewrite
overwrites and removes (the frames no longer written) only files the manifest names, so running the same command
into the same folder again replaces its own previous output. A folder that holds ``.txt`` files but no manifest (a
dataset's ``label_2``, someone's notes) is refused, and so is any folder an input is read from. Reading detection
files needs no manifest: folders written by older versions are scored as before.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Mapping

from m3det.errors import OutputError
from m3det.evaluation.kitti_format import write_detections
from m3det.io import check_output_path, named_path, read_file_list, same_path, write_file_list
from m3det.structures import Boxes3D

__all__ = ["MANIFEST", "MANIFEST_FORMAT", "check_detection_folder", "write_detection_folder"]

MANIFEST = ".m3det-detections.json"
MANIFEST_FORMAT = "m3det-detections/1"


def check_detection_folder(folder: str | Path, protected: Iterable[str | Path] = (), option: str = "",
                           owned: bool = False) -> set[str]:
    """The names of the files m3det wrote in ``folder`` before (empty for a new or empty folder).

    Args:
        protected: folders that inputs are read from (the dataset's, ``--gt``): never written to.
        option: the command-line option that named ``folder``, for the message.
        owned: ``folder`` is a fixed part of a folder m3det made (a run's ``val_detections``): its ``.txt`` files
            without a manifest are an older m3det's output, and are treated as written by m3det.
    Raises:
        OutputError: ``folder`` is a file, a protected folder, holds ``.txt`` files but no manifest, or its manifest
            cannot be read.
    """
    folder = check_output_path(option, folder, "folder")
    for p in protected:
        if same_path(folder, p):
            raise OutputError(f"{named_path(option, folder)}: an input folder (its files would be replaced by "
                              "detections); choose another folder")
    if not folder.is_dir():
        return set()
    manifest = folder / MANIFEST
    if manifest.is_file():
        try:
            names = read_file_list(manifest, MANIFEST_FORMAT)
        except ValueError as exc:
            raise OutputError(f"{manifest}: not a readable m3det detection manifest ({exc})") from None
        # plain file names only: a stale name is removed, and must not reach outside the folder
        return {n for n in names if n.endswith(".txt") and n == Path(n).name}
    txt = sorted(p.name for p in folder.glob("*.txt") if p.is_file())
    if owned:
        return set(txt)
    if txt:
        raise OutputError(f"{named_path(option, folder)}: holds {len(txt)} .txt file(s) ({txt[0]}"
                          f"{', ...' if len(txt) > 1 else ''}) and no {MANIFEST}, so they are not known to be "
                          "m3det's detections (or are an older m3det's); choose a new or empty folder")
    return set()


def write_detection_folder(folder: str | Path, detections: Mapping[str, tuple[Boxes3D, object]],
                           protected: Iterable[str | Path] = (), owned: bool = False, prune: bool = True) -> None:
    """Write ``folder/<frame_id>.txt`` for each ``frame_id: (boxes, calibration)``; with ``prune``, remove the
    files of the other frames that m3det wrote there before. The manifest names what the folder holds of m3det's.

    Raises:
        OutputError: as :func:`check_detection_folder`; or a file to write is there and is not m3det's.
    """
    folder = Path(folder)
    ours = check_detection_folder(folder, protected, owned=owned)
    names = {f"{fid}.txt" for fid in detections}
    clash = sorted(n for n in names - ours if (folder / n).exists())
    if clash:
        raise OutputError(f"{folder / clash[0]}: not a file m3det wrote (not in {MANIFEST}); it would be overwritten")
    folder.mkdir(parents=True, exist_ok=True)
    # named before they are written: a run killed half-way leaves every file m3det wrote in the manifest
    _write_manifest(folder, ours | names)
    for fid, (boxes, calib) in detections.items():
        write_detections(folder, fid, boxes, calib)
    if prune:
        for stale in sorted(ours - names):
            (folder / stale).unlink(missing_ok=True)
        _write_manifest(folder, names)


def _write_manifest(folder: Path, names: set[str]) -> None:
    write_file_list(folder / MANIFEST, MANIFEST_FORMAT, names)
