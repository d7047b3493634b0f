"""Text that is not ours, made safe for a viser markdown element.

viser's client renders raw HTML found in markdown, unsanitised (it parses it with the browser's
``DOMParser``), in the view origin: a condition label such as ``<img src=x onerror=...>`` in a
replay's title would run script there. Every piece of text that comes from a study config, a
participant code or the database therefore goes through :func:`md_text` before it is put into
``gui.add_markdown`` (or a markdown handle's ``content``).
"""

from __future__ import annotations

import string

_ENTITIES = {"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}
_MARKDOWN_PUNCTUATION = frozenset(string.punctuation) - set(_ENTITIES)


def md_text(text: object) -> str:
    """``text`` as literal markdown: it shows as the characters it holds, nothing else.

    HTML's special characters become entities (no tag, no attribute can open), every other
    ASCII punctuation character is backslash-escaped (no emphasis, link, image, code span or
    heading), and runs of whitespace, line breaks included, become one space (no new block).
    """
    out = []
    for ch in " ".join(str(text).split()):
        if ch in _ENTITIES:
            out.append(_ENTITIES[ch])
        elif ch in _MARKDOWN_PUNCTUATION:
            out.append("\\" + ch)
        else:
            out.append(ch)
    return "".join(out)
