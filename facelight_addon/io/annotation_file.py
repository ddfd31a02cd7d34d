"""The mirror-sphere annotations file (`mirror/annotations.json`, docs/capture-format.md): read it,
merge an edit into it, save it so that nothing the edit did not touch is lost, and say what a
corner detection adds to it.

A save is a three-way merge of documents in the annotations format:

- `base`: what the editor started from (the file as it was loaded; None when it started empty),
- `edited`: the editor's document now (complete quads and sphere circles),
- `disk`: the file as it is now.

Only what differs between `base` and `edited` is applied to `disk`:

- a quad (camera, bar) that `edited` has and `base` has not, or has with other corners, is written;
- a quad `base` has and `edited` has not was removed in the editor and is removed from the file,
  unless it is in `keep` (a quad whose corners are being placed again: the file keeps its
  previous four corners until the new quad is complete);
- sphere circles are written when added or changed, and never removed (no editor removes them);
- everything else in the file stays as it is: other cameras and bars, circles, unknown keys.

The merged document is validated, the previous file is copied to `annotations.json.bak` (one
generation), and the new file replaces the old one atomically (temporary sibling, rename). A
merge that changes nothing writes nothing (and leaves the .bak alone). A file that is not valid
JSON is never replaced: the save is refused and says why.
"""

from __future__ import annotations

import copy
import json
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from ..base.atomic import atomic_path
from ..base.errors import FaceLightError
from .capture import ANNOTATIONS_VERSION, Problem, validate_annotations

#: The previous file is kept beside the new one under its name plus this suffix.
BACKUP_SUFFIX = ".bak"

Key = tuple[str, str]  # (camera, bar)


def backup_path(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + BACKUP_SUFFIX)


def parse_annotations(text: str, label: str) -> dict:
    """The document of an annotations file's text; FaceLightError (one line) if it is not a JSON
    object."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise FaceLightError(f"line {err.lineno} column {err.colno}: invalid JSON: {err.msg}", label) from None
    if not isinstance(doc, dict):
        raise FaceLightError("is not a JSON object (expected an annotations document)", label)
    return doc


def read_annotations(path: str | Path, label: str | None = None) -> dict | None:
    """The annotations document in `path`, or None if there is no such file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as err:
        raise FaceLightError(f"cannot be read: {err}", label or str(path)) from None
    return parse_annotations(text, label or str(path))


def quads(doc: dict | None) -> dict[Key, list]:
    """{(camera, bar): 4 corners} of a document (entries that are not objects are skipped)."""
    out: dict[Key, list] = {}
    for cam, per_bar in ((doc or {}).get("corners") or {}).items():
        if isinstance(per_bar, dict):
            for bar, corners in per_bar.items():
                out[(cam, bar)] = corners
    return out


def circles(doc: dict | None) -> dict[str, dict]:
    sphere = (doc or {}).get("sphere")
    return dict(sphere) if isinstance(sphere, dict) else {}


@dataclass
class Merge:
    """What a merge changed in the file's document."""

    set_quads: list[Key] = field(default_factory=list)
    removed_quads: list[Key] = field(default_factory=list)
    set_circles: list[str] = field(default_factory=list)
    kept: list[Key] = field(default_factory=list)  # in `keep`: the file's corners stay

    @property
    def changed(self) -> bool:
        return bool(self.set_quads or self.removed_quads or self.set_circles)


def merge_annotations(disk: dict | None, base: dict | None, edited: dict,
                      keep: set[Key] | frozenset = frozenset()) -> tuple[dict, Merge]:
    """`disk` with what `edited` changed relative to `base` (module docstring); `disk` and the
    others are not modified."""
    base_quads, edited_quads = quads(base), quads(edited)
    if disk is None:
        merged: dict = {"version": edited.get("version", ANNOTATIONS_VERSION)}
        if circles(edited):
            merged["sphere"] = {}
        merged["corners"] = {}
    else:
        merged = copy.deepcopy(disk)
        merged.setdefault("version", edited.get("version", ANNOTATIONS_VERSION))
    m = Merge()
    base_circles, disk_circles, disk_quads = circles(base), circles(merged), quads(merged)
    for cam, circle in circles(edited).items():
        if circle != base_circles.get(cam) and circle != disk_circles.get(cam):
            _section(merged, "sphere")[cam] = copy.deepcopy(circle)
            m.set_circles.append(cam)
    for key, corners in edited_quads.items():
        if key in keep:
            continue
        cam, bar = key
        if corners != base_quads.get(key) and corners != disk_quads.get(key):
            per_bar = _section(merged, "corners").setdefault(cam, {})
            if not isinstance(per_bar, dict):
                raise FaceLightError(f"corners.{cam} is {type(per_bar).__name__}, not an object: fix the file first")
            per_bar[bar] = copy.deepcopy(corners)
            m.set_quads.append(key)
    for key in base_quads:
        if key in edited_quads:
            continue
        if key in keep:
            m.kept.append(key)
            continue
        cam, bar = key
        per_bar = (merged.get("corners") or {}).get(cam)
        if isinstance(per_bar, dict) and bar in per_bar:
            del per_bar[bar]
            m.removed_quads.append(key)
            if not per_bar:  # emptied by this removal
                del merged["corners"][cam]
    lost = _dropped(disk, merged, set(m.removed_quads))
    if lost:  # the contract of this module: a bug if it ever happens
        raise FaceLightError(f"the merge would drop {', '.join(lost[:3])} (a FaceLight bug: please report it)")
    return merged, m


def _section(doc: dict, key: str) -> dict:
    """doc[key] as an object to write into (created when absent or null)."""
    if doc.get(key) is None:
        doc[key] = {}
    if not isinstance(doc[key], dict):
        raise FaceLightError(f"{key} is {type(doc[key]).__name__}, not an object: fix the file first")
    return doc[key]


def _dropped(disk: dict | None, merged: dict, removed: set[Key]) -> list[str]:
    """Parts of `disk` missing from `merged` other than the quads removed on purpose."""
    if disk is None:
        return []
    lost = [k for k in disk if k not in merged]
    lost += [f"sphere.{cam}" for cam in circles(disk) if cam not in circles(merged)]
    kept = quads(merged)
    lost += [f"corners.{cam}.{bar}" for cam, bar in quads(disk) if (cam, bar) not in kept and (cam, bar) not in removed]
    return lost


@dataclass
class AnnotationsSave:
    """The outcome of `save_annotations`."""

    path: Path
    document: dict  # the file's document now
    merge: Merge
    written: bool  # False: nothing changed, nothing written
    backup: Path | None = None  # where the previous file went
    warnings: list[Problem] = field(default_factory=list)

    @property
    def n_quads(self) -> int:
        return len(quads(self.document))

    def summary(self) -> str:
        """'PATH: 1 quad changed, 3 sphere circles (12 quads in the file; previous file kept as
        annotations.json.bak)', or 'PATH unchanged (12 quads): nothing to save'."""
        m = self.merge
        if not self.written:
            return f"{self.path} unchanged ({_count(self.n_quads, 'quad')}): nothing to save"
        parts = [f"{_count(len(m.set_quads), 'quad')} changed"]
        if m.removed_quads:
            parts.append(f"{len(m.removed_quads)} removed")
        if m.set_circles:
            parts.append(_count(len(m.set_circles), "sphere circle"))
        tail = f"; previous file kept as {self.backup.name}" if self.backup else ""
        return f"{self.path}: {', '.join(parts)} ({_count(self.n_quads, 'quad')} in the file{tail})"


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def save_annotations(path: str | Path, edited: dict, base: dict | None, cameras: dict[str, dict],
                     bar_names: set[str], keep: set[Key] | frozenset = frozenset(),
                     label: str | None = None) -> AnnotationsSave:
    """Merge `edited` (relative to `base`) into the file at `path`, validate the result against
    the capture's `cameras` ({name: camera dict}) and `bar_names`, keep the previous file as
    `<path>.bak`, and write atomically. Raises FaceLightError (one line) and leaves the file and
    its .bak as they were on any problem."""
    path = Path(path)
    label = label or str(path)
    try:
        old = path.read_bytes()
    except FileNotFoundError:
        old = None
    except OSError as err:
        raise FaceLightError(f"annotations not saved: {label}: cannot be read: {err}") from None
    disk = None
    if old is not None:
        try:
            disk = parse_annotations(old.decode("utf-8"), label)
        except UnicodeDecodeError:
            raise FaceLightError(f"annotations not saved: {label}: not UTF-8 text; the file is kept as it is: "
                                 "fix it or move it away") from None
        except FaceLightError as err:
            raise FaceLightError(f"annotations not saved: {err}; the file is kept as it is: fix it or move it "
                                 "away") from None
    try:
        merged, m = merge_annotations(disk, base, edited, keep)
    except FaceLightError as err:
        raise FaceLightError(f"annotations not saved: {label}: {err}") from None
    if disk is not None and not m.changed:
        return AnnotationsSave(path, disk, m, written=False)
    try:
        text = json.dumps(merged, indent=1, allow_nan=False) + "\n"
    except ValueError:
        raise FaceLightError(f"annotations not saved: {label}: a corner or circle is not a finite number") from None
    backup = None
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8", newline="\n")
        problems = validate_annotations(tmp, cameras, set(bar_names), label=label)
        errors = [p for p in problems if p.severity == "error"]
        if errors:
            raise FaceLightError(f"annotations not saved: {errors[0]}"
                                 + (f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""))
        if old is not None:
            backup = backup_path(path)
            with atomic_path(backup) as tmp_backup:
                tmp_backup.write_bytes(old)
    return AnnotationsSave(path, merged, m, written=True, backup=backup,
                           warnings=[p for p in problems if p.severity != "error"])


# --- what a corner detection adds --------------------------------------------------------------
def detected_quads(result) -> dict[Key, list]:
    """The quads a `lights.detect.DetectionResult` measured itself: its annotations document also
    carries the given annotations it did not see (copied through), which are not detections."""
    written = quads(result.annotations)
    out: dict[Key, list] = {}
    for bar in result.bars:
        if not bar.name:
            continue
        for cam, corners in bar.corners.items():
            quad = [[float(x), float(y)] for x, y in corners]
            if written.get((cam, bar.name)) == quad:
                out[(cam, bar.name)] = quad
    return out


def outline_circles(result) -> dict[str, dict]:
    """The sphere circles a detection measured on the photos' outline (not the hints it was given)."""
    views = (result.report or {}).get("views") or {}
    return {cam: c for cam, c in circles(result.annotations).items()
            if ((views.get(cam) or {}).get("sphere") or {}).get("source") == "outline"}


def _reason_kind(reason: str) -> str:
    return re.sub(r"\d+(\.\d+)?", "#", reason)


def rejections(result) -> str:
    """What a detection threw away, in one line: '6 blobs rejected (5 x "19% of the outline lies on
    no side (...)", 1 x "..."); no bright reflection in cam02', and reflections seen in too few
    views."""
    views = (result.report or {}).get("views") or {}
    reasons = [r.get("reason", "") for v in views.values() for r in v.get("rejected") or []]
    parts = []
    if reasons:
        kinds = Counter(_reason_kind(r) for r in reasons)  # the same reason with other numbers
        first: dict[str, str] = {}
        for r in reasons:
            first.setdefault(_reason_kind(r), r)
        listed = ", ".join(f'{n} x "{first[k]}"' for k, n in kinds.most_common(3))
        if len(kinds) > 3:
            listed += f", {sum(n for _, n in kinds.most_common()[3:])} for other reasons"
        parts.append(f"{len(reasons)} blob{'' if len(reasons) == 1 else 's'} rejected ({listed})")
    empty = [cam for cam, v in views.items() if not v.get("blobs_found")]
    if empty:
        parts.append(f"no bright reflection in {', '.join(empty)}")
    few = sum(1 for b in (result.report or {}).get("unnamed") or [] if b.get("not_written"))
    if few:
        parts.append(f"{few} reflection{'' if few == 1 else 's'} seen in too few views")
    return "; ".join(parts) or "no reflection could be matched across the photos"
