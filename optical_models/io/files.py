"""The one atomic writer, the output-path check, and the run metadata of results files.

``atomic_write(path, write, verify=None)`` calls ``write(tmp)`` on a temporary
file in the target's folder, checks that something was written, forces it to
disk, calls ``verify(tmp)`` (the format's own re-read: header, size, content),
gives it the permissions the user's umask allows (``mkstemp`` makes 0600) and
renames it over ``path``. A failure at any point leaves no file and no
temporary behind: a full disk (ENOSPC, also when a library swallowed it and
left an empty or short file), an I/O error (EIO) or a read-only folder raise
``InputError`` naming the path and the cause; a failed verification too.

``check_output_path(path, suffixes)`` refuses, before any work is done, a path
that cannot be written: a directory, a parent that is missing or a file, a
folder where no file can be created.
"""
import datetime
import errno
import os
import pathlib
import platform
import subprocess
import tempfile

from optical_models.errors import InputError

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _os_error(path, e):
    why = os.strerror(e.errno) if e.errno else str(e)
    hint = " (is the disk full?)" if e.errno in (errno.ENOSPC, errno.EDQUOT) else ""
    return InputError("%s: cannot be written: %s%s; nothing was written" % (path, why, hint))


def umask():
    """The process's umask (read without changing it for longer than the call)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def check_output_path(path, suffixes=None, what="output"):
    """``path`` as a Path if a file can be written there, else ``InputError`` (checked before any work)."""
    path = pathlib.Path(os.fsdecode(path))
    if path.is_dir():
        raise InputError("%s: the %s path is a directory; name a file" % (path, what))
    if suffixes and path.suffix.lower() not in suffixes:
        raise InputError("%s: %s format %r is not supported (use %s)"
                         % (path, what, path.suffix, " or ".join(suffixes)))
    parent = path.parent
    if not parent.is_dir():
        blocker = next((p for p in [parent, *parent.parents] if p.exists()), None)
        if blocker is not None and not blocker.is_dir():
            raise InputError("%s: %s is a file, not a folder" % (path, blocker))
        raise InputError("%s: %s directory %s does not exist" % (path, what, parent))
    try:
        fd, probe = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".probe", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise InputError("%s: folder %s is not writable (%s)" % (path, parent, os.strerror(e.errno))) from None
    return path


def atomic_write(path, write, verify=None):
    """Write ``path`` through ``write(tmp_path)``, verified by ``verify(tmp_path)``, all or nothing."""
    path = pathlib.Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=path.suffix or ".tmp", dir=path.parent)
    except OSError as e:
        raise _os_error(path, e) from None
    os.close(fd)
    tmp = pathlib.Path(tmp)
    try:
        try:
            write(tmp)
        except (OSError, InputError):
            raise
        except Exception as e:   # a library's own error (OpenEXR raises RuntimeError on ENOSPC)
            text = (str(e).splitlines() or [type(e).__name__])[0].replace(str(tmp), str(path))
            raise InputError("%s: cannot be written: %s; nothing was written" % (path, text)) from None
        if tmp.stat().st_size == 0:
            raise InputError("%s: nothing was written (is the disk full?)" % path)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        if verify is not None:
            try:
                verify(tmp)
            except OSError:
                raise
            except Exception as e:
                raise InputError("%s: the written file does not read back (%s); nothing was written"
                                 % (path, str(e).splitlines()[0] if str(e) else type(e).__name__)) from None
        os.chmod(tmp, 0o666 & ~umask())
        os.replace(tmp, path)
    except OSError as e:
        raise _os_error(path, e) from None
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def atomic_write_text(path, text, verify=None):
    """``atomic_write`` of a UTF-8 text (a newline is added when missing), verified to read back equal."""
    text = text if text.endswith("\n") else text + "\n"

    def check(tmp):
        back = tmp.read_text(encoding="utf-8")
        if back != text:
            raise ValueError("%d of %d characters read back" % (len(back), len(text)))
        if verify is not None:
            verify(tmp)
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"), check)


def regular_file(path, what):
    """``path`` as a Path when it names an existing regular file; else InputError naming ``what`` it should be."""
    path = pathlib.Path(path)
    if not path.exists():
        raise InputError("%s: %s not found" % (path, what))
    if not path.is_file():
        raise InputError("%s: %s is not a regular file" % (path, what))
    return path


def run_metadata(**extra):
    """Machine, CPUs, date, load, Mitsuba variant and the committed commit (``-dirty`` when the tree differs)."""
    def git(*args):
        try:
            return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""
    commit = git("rev-parse", "HEAD") or "unknown"
    dirty = git("status", "--porcelain", "--untracked-files=no")
    try:
        import mitsuba as mi
        variant = mi.variant()
    except ImportError:
        variant = None
    return dict({"machine": "%s / %s" % (platform.platform(), platform.processor() or platform.machine()),
                 "cpus": os.cpu_count(), "date": datetime.datetime.now().isoformat(timespec="seconds"),
                 "git_commit": commit + ("-dirty" if dirty else ""), "variant": variant,
                 "loadavg_start": list(os.getloadavg())}, **extra)
