"""Writing files so that a crash never leaves half of one, and reading back only what is
whole and holds no code.

Every file the project writes goes through here:

- ``atomic_write_text`` / ``atomic_torch_save`` write a staging sibling
  (``.NAME.tmp-PID``) and rename it into place, so a reader sees the old file or the new
  one, never a part.
- ``save_memmap`` writes a TensorDict memory map and then a ``MANIFEST.json`` listing each
  file's size and SHA-256; ``load_memmap`` checks the manifest before mapping anything.
  Without the check a truncated file is extended with zeros when it is mapped
  (``torch.from_file`` with ``shared=True``), and training goes on with zero rows.
- ``load_memmap`` passes ``allow_pickle=False``: TensorDict otherwise unpickles a
  non-tensor leaf (``other.pickle``), which runs whatever code the file holds.
- ``load_weights`` is ``torch.load(..., weights_only=True)`` with one-line errors that name
  the file, for a file that is truncated, is not a checkpoint, or holds pickled objects.

Errors are ``DataFileError`` (a ``ValueError``): the command line prints them as one line.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import pickle
import re
import shutil
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

MANIFEST = "MANIFEST.json"
MANIFEST_FORMAT = "reshil-manifest-1"
_STAGING = re.compile(r"^\..+\.tmp(-\d+)?$")  # what staging_path names
_CHUNK = 1 << 20


class DataFileError(ValueError):
    """A file that cannot be read as what it should be: truncated, altered, or unsafe."""


def staging_path(path: pathlib.Path) -> pathlib.Path:
    """The sibling a write goes to before it is renamed to ``path``."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def is_staging(path: pathlib.Path) -> bool:
    """Whether ``path`` is a staging file or folder (of any process) left by a crash."""
    return bool(_STAGING.match(path.name))


def remove_staging(folder: pathlib.Path) -> list[pathlib.Path]:
    """Removes the staging files and folders directly in ``folder``; returns them."""
    removed = []
    if folder.is_dir():
        for child in folder.iterdir():
            if is_staging(child):
                remove(child)
                removed.append(child)
    return removed


def remove(path: pathlib.Path) -> None:
    """Removes a file or a folder tree; a missing one is fine."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _check_parents(path: pathlib.Path) -> None:
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise NotADirectoryError(f"cannot write {path}: {parent} is a file")
            return


def check_output_file(path: str | pathlib.Path) -> pathlib.Path:
    """``path`` if a file can be written there: not a folder, not under a file."""
    path = pathlib.Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"cannot write {path}: it is a folder; name a file")
    _check_parents(path)
    return path


def check_output_folder(path: str | pathlib.Path) -> pathlib.Path:
    """``path`` if a folder can be made there: not a file, not under a file."""
    path = pathlib.Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"cannot use {path} as a folder: it is a file")
    _check_parents(path)
    return path


def atomic_write_text(path: str | pathlib.Path, text: str) -> pathlib.Path:
    """Writes ``text`` to ``path`` through a staging file and a rename."""
    path = pathlib.Path(path)
    staging = staging_path(path)
    with staging.open("w") as handle:
        handle.write(text)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(staging, path)
    return path


def atomic_write_json(path: str | pathlib.Path, payload: Any) -> pathlib.Path:
    return atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=True))


def atomic_torch_save(payload: Any, path: str | pathlib.Path) -> pathlib.Path:
    """``torch.save`` through a staging file and a rename."""
    path = pathlib.Path(path)
    staging = staging_path(path)
    torch.save(payload, staging)
    os.replace(staging, path)
    return path


def atomic_copy(source: str | pathlib.Path, target: str | pathlib.Path) -> pathlib.Path:
    """A file or a folder tree copied to ``target`` through a staging sibling and a rename:
    ``target`` is never a half copy."""
    source, target = pathlib.Path(source), pathlib.Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = staging_path(target)
    remove(staging)
    if source.is_dir():
        shutil.copytree(source, staging)
    else:
        shutil.copyfile(source, staging)
    remove(target)
    os.replace(staging, target)
    return target


def atomic_save_png(figure, path: str | pathlib.Path) -> pathlib.Path:
    """A matplotlib figure as a PNG, through a staging file and a rename; the figure is
    closed."""
    from matplotlib import pyplot

    path = pathlib.Path(path)
    staging = staging_path(path)
    figure.savefig(staging, dpi=120, format="png")
    os.replace(staging, path)
    pyplot.close(figure)
    return path


def read_json(path: pathlib.Path, *, what: str) -> Any:
    """The JSON in ``path``; a missing or malformed file is a one-line error."""
    if not path.is_file():
        raise DataFileError(f"{path}: missing ({what})")
    try:
        return json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DataFileError(f"{path} is not valid JSON ({what}): {error}") from None


def load_weights(path: str | pathlib.Path, *, what: str = "checkpoint") -> Any:
    """``torch.load(path, weights_only=True)``: tensors and plain values only."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataFileError(f"{path}: no such file ({what})")
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except Exception as error:  # torch raises many types for corrupt or unsafe files
        # torch names the global a weights-only load refused; anything else is damage
        if isinstance(error, pickle.UnpicklingError) and "GLOBAL" in str(error):
            raise DataFileError(
                f"{path} holds objects other than tensors and plain values, which could "
                f"run code when loaded; refused ({what})") from None
        raise DataFileError(f"{path} is not a readable {what} (truncated or corrupt: "
                            f"{type(error).__name__})") from None


# ----------------------------------------------------------------------- memory maps

def _digest(path: pathlib.Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        while chunk := handle.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _files(folder: pathlib.Path) -> list[pathlib.Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.name != MANIFEST)


def write_manifest(folder: str | pathlib.Path) -> pathlib.Path:
    """Records the size and SHA-256 of every file under ``folder``."""
    folder = pathlib.Path(folder)
    files = {str(p.relative_to(folder)): {"bytes": p.stat().st_size, "sha256": _digest(p)}
             for p in _files(folder)}
    return atomic_write_json(folder / MANIFEST, {"format": MANIFEST_FORMAT, "files": files})


def verify_manifest(folder: str | pathlib.Path) -> None:
    """Checks that ``folder`` holds exactly the files of its manifest, each of the recorded
    size and checksum."""
    folder = pathlib.Path(folder)
    manifest = read_json(folder / MANIFEST, what="the file list of a saved memory map")
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT or \
            not isinstance(manifest.get("files"), dict):
        raise DataFileError(f"{folder / MANIFEST} is not a reshil manifest")
    listed = manifest["files"]
    present = {str(p.relative_to(folder)) for p in _files(folder)}
    extra = sorted(present - set(listed))
    if extra:
        raise DataFileError(f"{folder / extra[0]}: a file its manifest does not list "
                            "(added after it was written); refused")
    for name, record in listed.items():
        path = folder / name
        if name not in present:
            raise DataFileError(f"{path}: missing (listed in {folder / MANIFEST})")
        size = path.stat().st_size
        if not isinstance(record, dict) or size != record.get("bytes"):
            raise DataFileError(f"{path} holds {size} bytes, its manifest says "
                                f"{record.get('bytes') if isinstance(record, dict) else '?'}"
                                " (truncated or altered)")
        if _digest(path) != record.get("sha256"):
            raise DataFileError(f"{path}: checksum differs from its manifest (altered or "
                                "corrupt)")


def _check_sizes(folder: pathlib.Path) -> None:
    """For a memory map without a manifest (written by an older reshil): every leaf's file
    holds as many bytes as its recorded shape and dtype need."""
    for meta_file in folder.rglob("meta.json"):
        meta = read_json(meta_file, what="a TensorDict memory map's layout")
        if not isinstance(meta, dict):
            raise DataFileError(f"{meta_file} is not a TensorDict memory map's layout")
        for key, entry in meta.items():
            if not isinstance(entry, dict) or "shape" not in entry or "dtype" not in entry:
                continue
            dtype = getattr(torch, str(entry["dtype"]).removeprefix("torch."), None)
            if not isinstance(dtype, torch.dtype):
                raise DataFileError(f"{meta_file}: unknown dtype {entry['dtype']!r} of {key!r}")
            expected = int(torch.Size(entry["shape"]).numel()) * dtype.itemsize
            leaf = meta_file.parent / f"{key}.memmap"
            if not leaf.is_file() or leaf.stat().st_size != expected:
                size = leaf.stat().st_size if leaf.is_file() else "no"
                raise DataFileError(f"{leaf} holds {size} bytes where {expected} are needed "
                                    "(truncated or missing)")


def save_memmap(data: TensorDictBase, folder: str | pathlib.Path) -> pathlib.Path:
    """``data`` as a TensorDict memory map in ``folder`` (new), with its manifest."""
    folder = pathlib.Path(folder)
    data.memmap_(folder, copy_existing=True)  # rows of a memory-mapped storage are copied
    write_manifest(folder)
    return folder


def load_memmap(folder: str | pathlib.Path, *, what: str) -> TensorDictBase:
    """A memory map written by ``save_memmap``, checked against its manifest and loaded
    without unpickling anything; a copy in memory (the files are not kept mapped)."""
    folder = pathlib.Path(folder)
    if not (folder / "meta.json").is_file():
        raise DataFileError(f"{folder}: not a TensorDict memory map (no meta.json; {what})")
    if (folder / MANIFEST).is_file():
        verify_manifest(folder)
    else:
        _check_sizes(folder)
    try:
        data = TensorDict.load_memmap(folder, allow_pickle=False, mode="r")
        return data.to_tensordict()
    except RuntimeError as error:
        if "pickle" in str(error).lower():
            raise DataFileError(f"{folder} holds pickled data, which could run code when "
                                f"loaded; refused ({what})") from None
        raise DataFileError(f"{folder} is not a readable memory map ({what}): "
                            f"{str(error).splitlines()[0][:200]}") from None
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise DataFileError(f"{folder} is not a readable memory map ({what}): "
                            f"{type(error).__name__}: {str(error).splitlines()[0][:200]}"
                            ) from None
