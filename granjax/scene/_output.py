"""The output contract: granjax never deletes or overwrites a file it did not write.

``--out DIR`` (symlinks resolved first) may be

* a path that does not exist yet (it is created, with missing parent folders),
* an empty folder,
* a folder that holds an earlier granjax result: its :data:`MANIFEST` lists every entry, each
  a regular file whose size and SHA-256 are the ones granjax recorded when it wrote it. That
  result is replaced whole. A folder with a ``result.json`` but no manifest (a result copied
  with ``cp out/* data/``, which skips the hidden manifest), a file changed since granjax wrote
  it, or a manifest that cannot be read is user data: it is refused like any other folder.
  (Manifests of format 1, written before the checksums, list names only: such a folder is
  replaced only where every listed file is no newer than the manifest, which granjax wrote last.)

Anything else (a file, a folder with other files, an unwritable place) is an
:class:`~granjax.OutputError` (exit 2) raised *before* any fitting, and nothing is touched.

Writes are atomic: the files go to a fresh temporary folder beside ``DIR`` that is swapped in by
renames only when every file is complete; an interrupted or failed run leaves ``DIR`` as it was.
Concurrent runs into one folder are serialised at the swap by an exclusive ``flock`` on the
parent folder (and the state is checked again under it): every run ends with one complete result
and no error, the last one to finish winning.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from .._errors import OutputError
from .._signals import COMMIT_LOCK, register, unregister
from .._text import safe

__all__ = ["MANIFEST", "RESULT_FORMAT", "check_output_dir", "write_output_dir"]

MANIFEST = ".granjax-manifest.json"
RESULT_FORMAT = "granjax-result/"
#: the manifest's own format: 2 records each file's size and SHA-256 (1 listed names only)
MANIFEST_FORMAT = RESULT_FORMAT + "manifest-2"


def _resolve(out) -> Path:
    return Path(os.path.realpath(os.path.expanduser(os.fspath(out))))


def _hint() -> str:
    return ("granjax writes only into a new folder, an empty folder or one that holds an earlier "
            "granjax result; give --out another folder")


def _state(target: Path, shown: str) -> str:
    """``"absent"``, ``"empty"`` or ``"granjax"``; OutputError for anything granjax may not touch."""
    try:
        st = os.stat(target)
    except (FileNotFoundError, NotADirectoryError):  # a parent that is a file: see check_output_dir
        return "absent"
    except OSError as exc:
        raise OutputError(f"Output folder {shown} cannot be used: {safe(exc.strerror)}.") from None
    if not os.path.isdir(target):
        raise OutputError(f"Output path {shown} is an existing file, not a folder; it was left "
                          f"untouched. {_hint()}.")
    del st
    try:
        entries = sorted(os.listdir(target))
    except OSError as exc:
        raise OutputError(f"Output folder {shown} cannot be read: {safe(exc.strerror)}.") from None
    if not entries:
        return "empty"
    if _granjax_result(target, entries, shown):
        return "granjax"
    hint = _hint()
    if "result.json" in entries and MANIFEST not in entries:
        hint = ("it holds a result.json but no granjax manifest (.granjax-manifest.json), so "
                "granjax cannot tell your files from its own: a copied result is your data. "
                + hint)
    raise OutputError(f"Output folder {shown} already holds files that granjax did not write "
                      f"({', '.join(safe(e) for e in entries[:5])}{', ...' if len(entries) > 5 else ''}); "
                      f"nothing was changed. {hint}.")


def _names_only(target: Path, manifest: Path, names, shown: str) -> dict:
    """A format-1 manifest (names, no checksums) as format 2, where the files are provably as
    granjax left them: granjax wrote the manifest last, so every listed file must be a regular
    file no newer than it (a file edited, or copied in after it, is newer); else OutputError."""
    try:
        written = os.stat(manifest).st_mtime_ns
        out = {}
        for name in names:
            p = target / name
            st = os.lstat(p)
            if not os.path.isfile(p) or p.is_symlink() or st.st_mtime_ns > written:
                raise OutputError(f"Output folder {shown} holds a result of an older granjax "
                                  f"whose manifest has no checksums, and {safe(name)} is newer "
                                  "than it, so granjax cannot prove it is its own; nothing was "
                                  "changed. Delete that folder yourself if it is an old result, "
                                  "or give --out another folder.")
            out[name] = {"bytes": st.st_size, "sha256": _digest(p)}
        return out
    except OutputError:
        raise
    except OSError:
        return {}


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _granjax_result(target: Path, entries, shown: str) -> bool:
    """Whether ``target`` is exactly a result granjax wrote: a manifest of the current format
    whose entries are all the folder's other entries, each a regular file (not a link) with the
    recorded size and SHA-256. OutputError where it is a granjax result with more (or changed)
    files in it."""
    manifest = target / MANIFEST
    if MANIFEST not in entries or manifest.is_symlink() or not manifest.is_file():
        return False
    try:
        meta = json.loads(manifest.read_text("utf-8"))
        files = meta["files"]
        fmt = meta["format"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    if fmt == RESULT_FORMAT + "1" and isinstance(files, list):
        files = _names_only(target, manifest, files, shown)
    elif fmt != MANIFEST_FORMAT or not isinstance(files, dict):
        return False
    foreign = [e for e in entries if e != MANIFEST and e not in files]
    changed = []
    for name, rec in files.items():
        p = target / name
        try:
            ok = (isinstance(rec, dict) and name in entries and not p.is_symlink() and p.is_file()
                  and os.path.getsize(p) == rec.get("bytes") and _digest(p) == rec.get("sha256"))
        except OSError:
            ok = False
        if not ok and name in entries:
            changed.append(name)
    if not foreign and not changed:
        return True
    bad = foreign + changed
    what = ("files granjax did not write" if foreign else "") + \
           (" and " if foreign and changed else "") + \
           ("files changed since granjax wrote them" if changed else "")
    raise OutputError(f"Output folder {shown} holds an earlier granjax result and also {what} "
                      f"({', '.join(safe(e) for e in bad[:5])}{', ...' if len(bad) > 5 else ''}); "
                      f"nothing was changed. {_hint()} or move those files out.")


def check_output_dir(out) -> Path:
    """The resolved output folder, if granjax may write there (else OutputError, nothing touched).

    Called before fitting, so that a user learns at once that ``--out`` is wrong."""
    shown = safe(out, 200)
    if not os.fspath(out).strip():
        raise OutputError("The output folder is an empty name; give --out a folder (a new one, "
                          "an empty one or one that holds an earlier granjax result).")
    target = _resolve(out)
    _state(target, shown)
    parent = target.parent
    probe = parent
    while not probe.exists():
        probe = probe.parent
    if not os.path.isdir(probe):
        raise OutputError(f"Output folder {shown} cannot be created: {safe(probe)} is a file.")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise OutputError(f"Output folder {shown} cannot be written: no permission to write in "
                          f"{safe(probe, 200)}.")
    return target


@contextlib.contextmanager
def _parent_lock(parent: Path):
    fd = os.open(parent, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        try:
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)


def _write_manifest(tmp: Path) -> None:
    files = {e: {"bytes": os.path.getsize(tmp / e), "sha256": _digest(tmp / e)}
             for e in sorted(os.listdir(tmp)) if e != MANIFEST}
    (tmp / MANIFEST).write_text(json.dumps({"format": MANIFEST_FORMAT, "files": files}, indent=1) + "\n",
                                encoding="utf-8")


def write_output_dir(out, fill) -> Path:
    """Create ``out`` holding exactly the files ``fill(tmp_dir)`` writes, all or nothing.

    Follows the contract of the module docstring; returns the resolved folder."""
    shown = safe(out, 200)
    target = check_output_dir(out)
    parent = target.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.granjax-tmp-", dir=parent))
    except OSError as exc:
        raise OutputError(f"Output folder {shown} cannot be created: {safe(exc.strerror or exc)}.") from None
    register(tmp)
    try:
        fill(tmp)
        _write_manifest(tmp)
        os.chmod(tmp, 0o755)
        with COMMIT_LOCK, _parent_lock(parent):
            state = _state(target, shown)
            if state == "absent":
                os.rename(tmp, target)
            elif state == "empty" and Path.cwd().resolve() != target:
                os.replace(tmp, target)  # rename(2) replaces an empty folder
            elif state == "empty":  # the working folder itself: move the files in, manifest last
                names = sorted(os.listdir(tmp), key=lambda e: e == MANIFEST)
                for e in names:
                    os.replace(tmp / e, target / e)
                os.rmdir(tmp)
            else:
                old = Path(tempfile.mkdtemp(prefix=f".{target.name}.granjax-old-", dir=parent))
                os.rmdir(old)
                register(old)
                os.rename(target, old)
                try:
                    os.rename(tmp, target)
                except BaseException:
                    os.rename(old, target)
                    raise
                shutil.rmtree(old, ignore_errors=True)
                unregister(old)
    except OutputError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise OutputError(f"Output folder {shown} could not be written: {safe(exc.strerror or exc)}; "
                          "nothing was changed.") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        unregister(tmp)
    return target
