"""Paths in FaceLight's JSON files, as they are written and as each OS opens them.

capture.json names its files by paths relative to the capture folder, `/`-separated, so one
capture opens on Windows, macOS and Linux (docs/capture-format.md, "Paths"). `capture_relpath`
turns such a path, as any tool wrote it, into a checked `PurePosixPath`; `windows_warnings` says
why a valid one cannot be copied to Windows; `native_path` joins one to the capture folder as
this OS opens it. `foreign_path` reads a path that may lie anywhere (the batch manifest's).

Errors and warnings. A path is refused (`BadPath`) when it names no file in the folder on some OS,
or a different file on one OS than on another: empty, NUL, absolute (`/x`, `C:\\x`, `C:/x`),
drive-relative (`C:x`: relative to drive C's current folder, another place in every process),
UNC (`\\\\server\\share`, `//server/share`), Win32 namespace prefixes (`\\\\?\\`, `\\\\.\\`),
`..` out of the folder, and three names Windows reads as something else: a `:` (an NTFS
alternate data stream: `a.exr:b` is stream b of a.exr), a trailing dot or space (Win32 drops it:
`a.exr.` opens a.exr) and a device name (CON, PRN, AUX, NUL, COM1-9, LPT1-9, with any extension:
`aux.exr` opens the AUX device, so a capture made on Linux with it reads or writes a device on
Windows, or hangs on CON). A name is only a warning when Windows refuses it loudly and nothing is
read wrongly: `<>"|?*` and control characters (the capture works where it is, but cannot be
copied to Windows: the copy fails naming the file).

Lexical `..`: `a/../b` is `b`, as Win32 resolves it, whatever `a` is (a symbolic link `a` would
make the POSIX kernel go elsewhere); so every OS opens the same file. Case: Windows and macOS
compare names case-insensitively, Linux does not, so paths are kept as written and compared
exactly; the capture validator warns when two differ only in case (one file there, two here).
"""

from __future__ import annotations

import ntpath
import os
import re
from pathlib import PurePosixPath, PureWindowsPath

#: Win32's MAX_PATH, the terminating NUL included: a path this long or longer opens only with the
#: `\\?\` prefix, unless the registry's LongPathsEnabled is set and the program opts in (not ours to set).
MAX_PATH = 260
WINDOWS_DEVICES = frozenset({"CON", "PRN", "AUX", "NUL", "CONIN$", "CONOUT$",
                             *(f"{d}{i}" for d in ("COM", "LPT") for i in (*"123456789", "¹", "²", "³"))})
#: refused by Windows in a file name (loudly: a warning); ':' is an error, see the module docstring
WINDOWS_INVALID = frozenset('<>"|?*') | frozenset(map(chr, range(1, 32)))
RELATIVE = "a path relative to the capture folder"
_DRIVE = re.compile(r"[A-Za-z]:")


class BadPath(ValueError):
    """Why a path from a JSON file is refused: `message` says what it is ("is an absolute path
    '/x'"), `expected` what was expected, in the validator's words."""

    def __init__(self, message: str, expected: str = RELATIVE):
        self.message, self.expected = message, expected
        super().__init__(f"{message} (expected {expected})")


def _check_name(name: str, value: str) -> None:
    """One path component against the names Windows reads as something else (module docstring)."""
    if ":" in name:
        raise BadPath(f"has {name!r} in {value!r}: ':' names an NTFS data stream on Windows",
                      "file names without ':'")
    if name[-1] in ". ":
        raise BadPath(f"has {name!r} in {value!r}, ending in a {'dot' if name[-1] == '.' else 'space'} that "
                      "Windows drops (it would open another file)", "file names not ending in '.' or ' '")
    device = name.partition(".")[0].rstrip(" ").upper()
    if device in WINDOWS_DEVICES:
        raise BadPath(f"has {name!r} in {value!r}, a device name on Windows ({device})",
                      "no device name (CON, PRN, AUX, NUL, COM1-9, LPT1-9, with any extension)")


def capture_relpath(value: str) -> PurePosixPath:
    """The checked, normalised form of a capture-relative path from JSON: `\\` read as `/` (a
    tool on Windows writing os.path.join output), `.` and empty components dropped, `..` resolved
    inside the folder. Raises BadPath with the reason (module docstring)."""
    if not isinstance(value, str) or not value.strip():
        raise BadPath("is an empty path" if isinstance(value, str) else f"is not a string ({type(value).__name__})")
    if "\0" in value:
        raise BadPath(f"contains a NUL character: {value!r}")
    s = value.replace("\\", "/")
    if s.startswith(("//?/", "//./")):
        raise BadPath(f"is a Windows device or namespace path {value!r}")
    if s.startswith("//"):
        raise BadPath(f"is a network (UNC) path {value!r}")
    if s.startswith("/"):
        raise BadPath(f"is an absolute path {value!r}")
    if _DRIVE.match(s):
        if s[2:3] == "/":
            raise BadPath(f"is an absolute path {value!r} (drive {s[:2]})")
        raise BadPath(f"is a drive-relative path {value!r} (relative to drive {s[:2]}'s current folder on Windows)")
    parts: list[str] = []
    for name in s.split("/"):
        if name in ("", "."):
            continue
        if name == "..":
            if not parts:
                raise BadPath(f"leads out of the capture folder: {value!r}", "a path inside the capture folder")
            parts.pop()
            continue
        _check_name(name, value)
        parts.append(name)
    if not parts:
        raise BadPath(f"names the capture folder itself: {value!r}", "a file inside the capture folder")
    return PurePosixPath(*parts)


def windows_warnings(rel: PurePosixPath) -> list[str]:
    """Why a valid relative path cannot exist on Windows (characters it refuses), [] when it can."""
    return [f"has {name!r}, with {bad[0]!r}: Windows refuses it, so the capture cannot be copied there"
            for name in rel.parts if (bad := sorted(set(name) & WINDOWS_INVALID))]


def file_name_problem(name: str) -> str | None:
    """Why `name` cannot be one file name on every OS, or None. FaceLight names outputs after
    cameras and frames (`renders/FRAME/CAMERA.exr`, `preview/CAMERA.png`) and batch folders after
    captures, so these names must be file names everywhere: no separator (a subfolder), none of
    the characters Windows refuses, and none of the names it reads as another file."""
    if name in (".", ".."):
        return f"{name!r} is not a file name"
    if "/" in name or "\\" in name:
        return f"{name!r} has a path separator (it would make a subfolder of its outputs)"
    if bad := sorted(set(name) & (WINDOWS_INVALID | {":"})):
        return f"{name!r} has {bad[0]!r}, which Windows refuses in file names"
    try:
        _check_name(name, name)
    except BadPath as err:
        return err.message
    return None


def _windows_absolute(path: str) -> bool:
    """A drive or UNC path with its root (`C:\\x`, `\\\\server\\share\\x`): not `C:x`, not `\\x`."""
    drive, rest = ntpath.splitdrive(path)
    return bool(drive) and rest[:1] in ("\\", "/")


def windows_long_path(path: str, margin: int = 0) -> str:
    """An absolute Windows path that opens whatever its length: MAX_PATH or longer (less `margin`,
    the characters a caller will append: a temporary name) gets the `\\\\?\\` prefix
    (`\\\\?\\UNC\\server\\share\\...` for a UNC path), normalised first since the prefix turns
    Win32's normalisation off (no `/`, `.` or `..` is read then). Shorter or relative paths, and
    prefixed ones, are returned as they are."""
    prefixed = path.replace("/", "\\").startswith(("\\\\?\\", "\\\\.\\"))
    if len(path) + margin < MAX_PATH or prefixed or not _windows_absolute(path):
        return path
    full = ntpath.normpath(path)
    return "\\\\?\\UNC\\" + full[2:] if full.startswith("\\\\") else "\\\\?\\" + full


def file_url(path: str, windows: bool = os.name == "nt") -> str:
    """The file:// URL of an absolute path, as a browser opens it. A Windows path loses its long
    path prefix first (`\\\\?\\C:\\...` -> `C:\\...`, `\\\\?\\UNC\\server\\...` -> `\\\\server\\...`):
    no browser reads `file://%3F/C%3A/...`."""
    if not windows:
        return PurePosixPath(path).as_uri()
    if path.startswith("\\\\?\\UNC\\"):
        path = "\\\\" + path[8:]
    elif path.startswith("\\\\?\\"):
        path = path[4:]
    return PureWindowsPath(path).as_uri()


def native_path(root: str | os.PathLike, rel: str | PurePosixPath, flavour=os.path) -> str:
    """The file `rel` (capture-relative, checked by `capture_relpath` if a string) of the capture
    folder `root`, as the OS of `flavour` (this one's `os.path`; `ntpath` or `posixpath` in tests)
    opens it: its separators, and on Windows the long-path prefix (`windows_long_path`)."""
    parts = (rel if isinstance(rel, PurePosixPath) else capture_relpath(rel)).parts
    joined = flavour.join(os.fspath(root), *parts)
    if flavour.sep != "\\":
        return joined
    if len(joined) >= MAX_PATH and not _windows_absolute(joined) and flavour is os.path:
        joined = flavour.abspath(joined)  # only this OS knows its current folder
    return windows_long_path(joined)


def foreign_path(value: str, flavour=os.path) -> str:
    """A path a user wrote on any OS that may lie anywhere (the batch manifest's folders), as this
    OS reads it: on POSIX `\\` is the separator it is on Windows; a Windows drive or UNC path, which
    names nothing on POSIX, raises BadPath. Relative paths stay relative."""
    if not isinstance(value, str) or not value.strip():
        raise BadPath("is an empty path", "a path")
    if "\0" in value:
        raise BadPath(f"contains a NUL character: {value!r}", "a path")
    if flavour.sep == "\\":
        return value
    if _DRIVE.match(value) or value.startswith("\\\\"):
        raise BadPath(f"is a Windows path {value!r}, which names nothing on this machine",
                      "a path of this machine, or one relative to the file")
    return value.replace("\\", "/")
