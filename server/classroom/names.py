"""People's names in the queue and on the lease: what may be a name, and when two are the same.

A name is normalised with NFKC and its whitespace collapsed; it is refused (422, field
``name``) when it holds a control character (C0, C1, DEL), a bidirectional override or isolate,
or an invisible zero-width / format character, or when nothing is left after stripping.

Two names are the same person when their *keys* are equal: the Unicode TR39 confusable
skeleton of the case-folded name, so ``ⅼecturer`` (a Roman numeral), ``аlice`` (a Cyrillic a)
and ``b\\u043eb`` collide with ``lecturer``, ``alice`` and ``bob``, and a reserved name stays
reserved under every disguise.

The confusables data is Unicode's ``confusables.txt`` as shipped by the
``confusable-homoglyphs`` package, which stores each mapping in both directions. TR39 maps
every source character to a prototype that is never itself mapped, so in that table a source
has exactly one neighbour and a prototype is the centre of its star; a star of two single
characters is ambiguous there, and both are mapped to the smaller code point, which keeps
the equivalence (who collides with whom) exactly as TR39 defines it.
"""

from __future__ import annotations

import functools
import json
import unicodedata
from pathlib import Path

import confusable_homoglyphs

__all__ = ["NameError_", "clean_name", "name_key", "skeleton", "RESERVED"]

#: Names nobody may take (compared by key).
RESERVED = ("lecturer",)

_BIDI = {chr(c) for c in (*range(0x202A, 0x202F), *range(0x2066, 0x206A), 0x200E, 0x200F, 0x061C)}
# Invisible characters that are not controls (Cf/Mn with no width), commonly used to disguise.
_INVISIBLE = {
    chr(c)
    for c in (
        0x200B,
        0x200C,
        0x200D,
        0x2060,
        0x2061,
        0x2062,
        0x2063,
        0x2064,
        0xFEFF,
        0x00AD,
        0x034F,
        0x180E,
        0x3164,
        0xFFA0,
        0x115F,
        0x1160,
        0x17B4,
        0x17B5,
    )
}


class NameError_(ValueError):  # noqa: N801 - not the builtin NameError
    """A name that may not be used; ``str()`` says why (for a 422 naming ``name``)."""


def clean_name(name: str) -> str:
    """The display form of ``name`` (NFKC, whitespace collapsed); raises ``NameError_``."""
    text = unicodedata.normalize("NFKC", name)
    for ch in text:
        cp = ord(ch)
        if cp < 0x20 or 0x7F <= cp <= 0x9F:
            raise NameError_(f"name must not contain control characters (U+{cp:04X})")
        if ch in _BIDI:
            raise NameError_(f"name must not contain bidirectional controls (U+{cp:04X})")
        if ch in _INVISIBLE or unicodedata.category(ch) == "Cf":
            raise NameError_(f"name must not contain invisible characters (U+{cp:04X})")
        if unicodedata.category(ch) in ("Cs", "Co", "Cn"):
            raise NameError_(f"name must not contain unassigned or private characters (U+{cp:04X})")
    text = " ".join(text.split())
    if not text:
        raise NameError_("name must not be blank")
    return text


@functools.cache
def _prototypes() -> dict[str, str]:
    """Source character -> its TR39 prototype (see the module docstring)."""
    path = Path(confusable_homoglyphs.__file__).with_name("confusables.json")
    raw: dict[str, list[dict[str, str]]] = json.loads(path.read_text(encoding="utf-8"))

    def bare(s: str) -> str:  # the table wraps right-to-left characters in LRM marks
        return s.replace("\u200e", "")

    graph: dict[str, set[str]] = {}
    for key, entries in raw.items():
        graph.setdefault(bare(key), set()).update(bare(e["c"]) for e in entries)
    out: dict[str, str] = {}
    for src, near in graph.items():
        if len(src) != 1 or len(near) != 1:
            continue  # a sequence, or the centre of a star: a prototype
        (proto,) = near
        if len(proto) == 1 and len(graph.get(proto, ())) == 1:
            proto = min(src, proto)  # a pair: one representative for both
        if proto != src:
            out[src] = proto
    return out


def skeleton(text: str) -> str:
    """TR39 ``skeleton``: NFD, each character to its prototype, NFD again."""
    table = _prototypes()
    mapped = "".join(table.get(ch, ch) for ch in unicodedata.normalize("NFD", text))
    return unicodedata.normalize("NFD", mapped)


@functools.lru_cache(maxsize=8192)  # the queue compares every waiting name on each join
def name_key(name: str) -> str:
    """What makes two names the same person: the skeleton of the case-folded name (case,
    spacing, compatibility forms and look-alike characters ignored)."""
    text = " ".join(unicodedata.normalize("NFKC", name).split())
    return skeleton(skeleton(text).casefold())


def is_reserved(name: str) -> bool:
    key = name_key(name)
    return any(key == name_key(r) for r in RESERVED)
