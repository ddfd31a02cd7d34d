"""The subset of YAML that OpenCV's FileStorage writes, parsed with line numbers for errors: block
mappings and sequences, flow collections, plain and quoted scalars, comments, directives, and the
`!!opencv-matrix` / `!!opencv-nd-matrix` tags (`opencv_matrix`, also used for OpenCV's JSON)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from ...base.errors import FaceLightError
from .files import read_text


class _Map(dict):
    """A mapping that remembers the line of each key (for error messages)."""

    def __init__(self):
        super().__init__()
        self.lines: dict = {}


_KEY_RE = re.compile(r"""^("(?:[^"\\]|\\.)*"|'(?:[^']|'')*'|[^\s\-\[\]{},#"'][^:#]*?|-[^\s:#][^:#]*?)\s*:(?:\s+|$)""")


class _YamlSubset:
    """Block mappings and sequences by indentation, flow [..] / {..} (also over several lines),
    plain and quoted scalars, comments, the `%YAML` directive and `---`, and OpenCV's
    `!!opencv-matrix` / `!!opencv-nd-matrix` tags. Anchors, aliases, multi-line scalars and other
    YAML features are refused with the line number."""

    def __init__(self, text: str, path: Path):
        self.path = path
        self.lines = []  # (lineno, indent, content)
        for lineno, raw in enumerate(text.splitlines(), 1):
            if "\t" in raw[: len(raw) - len(raw.lstrip())]:
                raise FaceLightError("tabs are not allowed in YAML indentation", self.where(lineno))
            content = _strip_comment(raw).rstrip()
            stripped = content.strip()
            if stripped.startswith("--- "):
                raise FaceLightError("content on the '---' line is not supported", self.where(lineno))
            if not stripped or stripped.startswith("%") or stripped in ("---", "..."):
                continue
            self.lines.append([lineno, len(content) - len(content.lstrip()), stripped])

    def where(self, lineno) -> str:
        return f"{self.path}:{lineno}"

    def parse(self):
        if not self.lines:
            raise FaceLightError("the file holds no data", str(self.path))
        value, i = self.block(0, self.lines[0][1])
        if i < len(self.lines):
            raise FaceLightError("unexpected content (bad indentation?)", self.where(self.lines[i][0]))
        return value

    def block(self, i, indent):
        content = self.lines[i][2]
        if content == "-" or content.startswith("- "):
            return self.sequence(i, indent)
        if _KEY_RE.match(content):
            return self.mapping(i, indent)
        if len(self.lines) == 1 or content[0] in "[{":
            value, i2 = self.inline_value(i, content, self.lines[i][0])
            return value, i2
        raise FaceLightError(f"expected 'key: value', got {content!r}", self.where(self.lines[i][0]))

    def mapping(self, i, indent):
        out = _Map()
        while i < len(self.lines) and self.lines[i][1] == indent:
            lineno, _, content = self.lines[i]
            m = _KEY_RE.match(content)
            if content == "-" or content.startswith("- ") or not m:
                raise FaceLightError(f"expected 'key: value', got {content!r}", self.where(lineno))
            key = _unquote(m.group(1).strip(), self.where(lineno))
            rest = content[m.end():].strip()
            if key in out:
                raise FaceLightError(f"key {key!r} appears twice (first on line {out.lines[key]})", self.where(lineno))
            tag = None
            if rest.startswith("!"):
                tag, _, rest = rest.partition(" ")
                rest = rest.strip()
            if rest:
                value, i = self.inline_value(i, rest, lineno)
            else:
                i += 1
                nxt = self.lines[i] if i < len(self.lines) else None
                if nxt is not None and nxt[1] > indent:
                    value, i = self.block(i, nxt[1])
                elif nxt is not None and nxt[1] == indent and (nxt[2] == "-" or nxt[2].startswith("- ")):
                    value, i = self.sequence(i, indent)
                else:
                    value = None
            out[key] = _apply_tag(tag, value, key, self.where(lineno))
            out.lines[key] = lineno
        if i < len(self.lines) and self.lines[i][1] > indent:
            raise FaceLightError("unexpected indentation", self.where(self.lines[i][0]))
        return out, i

    def sequence(self, i, indent):
        out = []
        while i < len(self.lines) and self.lines[i][1] == indent:
            lineno, _, content = self.lines[i]
            if not (content == "-" or content.startswith("- ")):
                break
            rest = content[1:].strip()
            if not rest:
                i += 1
                nxt = self.lines[i] if i < len(self.lines) else None
                if nxt is not None and nxt[1] > indent:
                    value, i = self.block(i, nxt[1])
                else:
                    value = None
            elif _KEY_RE.match(rest) and rest[0] not in "[{":
                # '- key: value' opens a mapping whose keys line up with 'key'
                self.lines[i] = [lineno, indent + (len(content) - len(rest)), rest]
                value, i = self.mapping(i, self.lines[i][1])
            else:
                value, i = self.inline_value(i, rest, lineno)
            out.append(value)
        if i < len(self.lines) and self.lines[i][1] > indent:
            raise FaceLightError("unexpected indentation", self.where(self.lines[i][0]))
        return out, i

    def inline_value(self, i, text, lineno):
        """A scalar, or a flow collection that may continue on the following lines."""
        if text[0] in "&*|>":
            raise FaceLightError(f"YAML feature {text[0]!r} is not supported here", self.where(lineno))
        if text[0] not in "[{":
            return _scalar(text, self.where(lineno)), i + 1
        owner_indent = self.lines[i][1]
        parts, i = [text], i + 1
        while _flow_depth("".join(parts), self.where(lineno)) > 0:
            # continuation lines are indented deeper than the line that opened the collection
            if i >= len(self.lines) or self.lines[i][1] <= owner_indent:
                raise FaceLightError(f"unclosed {text[0]!r}", self.where(lineno))
            parts.append(" " + self.lines[i][2])
            i += 1
        return _Flow("".join(parts), self.where(lineno)).parse(), i


def _strip_comment(line: str) -> str:
    quote = None
    for k, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'" and (k == 0 or line[k - 1] in " \t[{,:"):
            quote = ch
        elif ch == "#" and (k == 0 or line[k - 1] in " \t"):
            return line[:k]
    return line


def _flow_depth(text: str, where: str) -> int:
    depth, quote = 0, None
    for ch in text:
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
            if depth < 0:
                raise FaceLightError(f"unbalanced {ch!r}", where)
    return depth


class _Flow:
    """Recursive descent over a flow collection: [a, b], {k: v}, nested, quoted strings."""

    def __init__(self, text: str, where: str):
        self.s, self.k, self.where = text, 0, where

    def parse(self):
        value = self.value()
        self.ws()
        if self.k != len(self.s):
            raise FaceLightError(f"unexpected {self.s[self.k:]!r} after a flow collection", self.where)
        return value

    def ws(self):
        while self.k < len(self.s) and self.s[self.k] in " \t":
            self.k += 1

    def value(self):
        self.ws()
        if self.k >= len(self.s):
            raise FaceLightError("a flow collection ends early", self.where)
        ch = self.s[self.k]
        if ch == "[":
            return self.collection("]", self.value)
        if ch == "{":
            return self.collection("}", self.pair)
        return _scalar(self.token(), self.where)

    def collection(self, close, item):
        self.k += 1
        items = []
        self.ws()
        if self.k < len(self.s) and self.s[self.k] == close:
            self.k += 1
            return _map_from_pairs(items, self.where) if close == "}" else items
        while True:
            items.append(item())
            self.ws()
            if self.k >= len(self.s):
                raise FaceLightError(f"missing {close!r}", self.where)
            if self.s[self.k] == ",":
                self.k += 1
                self.ws()
                if self.k < len(self.s) and self.s[self.k] == close:  # trailing comma
                    self.k += 1
                    break
                continue
            if self.s[self.k] == close:
                self.k += 1
                break
            raise FaceLightError(f"expected ',' or {close!r} at {self.s[self.k:self.k + 20]!r}", self.where)
        return _map_from_pairs(items, self.where) if close == "}" else items

    def pair(self):
        self.ws()
        key = _unquote(self.token(stop=":,}"), self.where)
        self.ws()
        if self.k >= len(self.s) or self.s[self.k] != ":":
            raise FaceLightError(f"expected ':' after key {key!r}", self.where)
        self.k += 1
        return key, self.value()

    def token(self, stop=",]}"):
        self.ws()
        if self.k < len(self.s) and self.s[self.k] in "\"'":
            q = self.s[self.k]
            end = self.s.find(q, self.k + 1)
            if end < 0:
                raise FaceLightError("unclosed quote", self.where)
            tok, self.k = self.s[self.k:end + 1], end + 1
            return tok
        start = self.k
        while self.k < len(self.s) and self.s[self.k] not in stop:
            self.k += 1
        return self.s[start:self.k].strip()


def _map_from_pairs(pairs, where):
    out = _Map()
    for key, value in pairs:
        if key in out:
            raise FaceLightError(f"key {key!r} appears twice", where)
        out[key] = value
    return out


def _unquote(text: str, where: str) -> str:
    if len(text) >= 2 and text[0] == text[-1] == '"':
        try:
            return json.loads(text)
        except ValueError:
            raise FaceLightError(f"bad quoted string {text}", where) from None
    if len(text) >= 2 and text[0] == text[-1] == "'":
        return text[1:-1].replace("''", "'")
    return text


_SPECIAL_FLOATS = {".nan": math.nan, ".inf": math.inf, "+.inf": math.inf, "-.inf": -math.inf}


_INT_RE = re.compile(r"^[-+]?\d+$")


_FLOAT_RE = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def _scalar(text: str, where: str):
    text = text.strip()
    if not text or text == "~" or text.lower() == "null":
        return None
    if text[0] in "\"'":
        return _unquote(text, where)
    if _INT_RE.match(text):
        return int(text)
    if _FLOAT_RE.match(text):
        return float(text)
    if text.lower() in _SPECIAL_FLOATS:
        return _SPECIAL_FLOATS[text.lower()]
    if text in ("true", "false"):
        return text == "true"
    return text


_DT_RE = re.compile(r"^(\d*)([ucwsifdrh])$")


def opencv_matrix(value, key: str, where: str, nd: bool = False) -> np.ndarray:
    """The array of an `!!opencv-matrix` (rows, cols, dt, data) or `!!opencv-nd-matrix`
    (sizes, dt, data) mapping; OpenCV's JSON writes the same fields with "type_id"."""
    if not isinstance(value, dict):
        raise FaceLightError(f"{key}: an opencv-matrix must be a mapping with rows, cols, dt, data", where)
    need = ("sizes", "dt", "data") if nd else ("rows", "cols", "dt", "data")
    missing = [k for k in need if k not in value]
    if missing:
        raise FaceLightError(f"{key}: opencv-matrix lacks {', '.join(missing)}", where)
    dt = value["dt"]
    m = _DT_RE.match(str(dt))
    if not m:
        raise FaceLightError(f"{key}: unsupported opencv-matrix dt {dt!r}", where)
    channels = int(m.group(1) or 1)
    if nd:
        shape = tuple(value["sizes"]) if isinstance(value["sizes"], list) else (value["sizes"],)
    else:
        shape = (value["rows"], value["cols"])
    if not all(isinstance(s, int) and s >= 0 for s in shape):
        raise FaceLightError(f"{key}: opencv-matrix sizes must be non-negative integers (got {shape})", where)
    if channels > 1:
        shape = shape + (channels,)
    data = value["data"]
    if not isinstance(data, list):
        data = [data]
    try:
        arr = np.array(data, dtype=np.float64)
    except (TypeError, ValueError):
        raise FaceLightError(f"{key}: opencv-matrix data must be numbers", where) from None
    if arr.ndim != 1 or arr.size != int(np.prod(shape)):
        raise FaceLightError(f"{key}: opencv-matrix has {arr.size} data values, rows x cols x channels = "
                             f"{int(np.prod(shape))}", where)
    return arr.reshape(shape)


def _apply_tag(tag, value, key, where):
    if tag is None:
        return value
    if tag == "!!opencv-matrix":
        return opencv_matrix(value, key, where)
    if tag == "!!opencv-nd-matrix":
        return opencv_matrix(value, key, where, nd=True)
    if tag in ("!!str", "!!float", "!!int", "!!seq", "!!map"):
        return value
    raise FaceLightError(f"{key}: unsupported YAML tag {tag}", where)


def parse_opencv_yaml(path: Path):
    text = read_text(path)
    first = text.lstrip("\ufeff").split("\n", 1)[0].strip()
    if first.startswith("%YAML") and not re.match(r"^%YAML[: ]1\.\d+$", first):
        raise FaceLightError(f"unsupported YAML version directive {first!r} (expected %YAML:1.0)", f"{path}:1")
    return _YamlSubset(text.lstrip("\ufeff"), path).parse()
