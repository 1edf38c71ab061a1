"""Griffe extension: split ``a, b: description`` items of Args/Attributes/Raises sections.

The package's docstrings document related parameters together (``obs_dim, act_dim: the
observation and action sizes.``), as TorchRL does. Griffe's Google parser would take
``"obs_dim, act_dim"`` for one unknown parameter; this extension rewrites such an item into one
item per name, each with the whole description, so every parameter gets its row in the API
reference and griffe can still warn about names that are really absent from a signature.
A Raises item written ``ValueError / KeyError naming the problem`` (no colon, wrapped lines
not indented) is read as ``ValueError, KeyError: naming the problem``.
"""

from __future__ import annotations

import re

from griffe import Extension

_SECTION = re.compile(r"^(\s*)(Args|Arguments|Parameters|Params|Attributes|Other Parameters|Raises):\s*$")
_SLASHED = re.compile(r"^(\s+)(\w+(?:\s*/\s*\w+)+)\s+([^:]*)$")
_ITEM = re.compile(r"^(\s+)(\*{0,2}\w+(?:\s*,\s*\*{0,2}\w+)+)(\s*:.*)$")


def split_name_lists(text: str) -> str:
    """Rewrite ``a, b: desc`` items (with their continuation lines) into one item per name.

    Examples:
        >>> print(split_name_lists("Args:\\n    a, b: sizes.\\n        more.\\n    c: x."))
        Args:
            a: sizes.
                more.
            b: sizes.
                more.
            c: x.
        >>> print(split_name_lists("Raises:\\n    ValueError / KeyError naming it."))
        Raises:
            ValueError: naming it.
            KeyError: naming it.
    """
    lines = text.split("\n")
    out: list[str] = []
    i = 0
    section_indent: int | None = None
    raises = False
    while i < len(lines):
        line = lines[i]
        head = _SECTION.match(line)
        if head:
            section_indent = len(head.group(1))
            raises = head.group(2) == "Raises"
            out.append(line)
            i += 1
            continue
        stripped = line.strip()
        indent = len(line) - len(line.lstrip())
        if section_indent is not None and stripped and indent <= section_indent:
            section_indent = None  # the section ended
        slashed = _SLASHED.match(line) if raises and section_indent is not None else None
        if slashed:
            names = ", ".join(n.strip() for n in slashed.group(2).split("/"))
            line = f"{slashed.group(1)}{names}: {slashed.group(3)}"
            # its wrapped lines at the same indentation are continuation lines
            k = i + 1
            while (k < len(lines) and lines[k].strip() and lines[k].startswith(slashed.group(1))
                   and not lines[k][len(slashed.group(1))].isspace()
                   and not re.match(r"^\s+\w+:", lines[k])):
                lines[k] = "    " + lines[k]
                k += 1
        item = _ITEM.match(line) if section_indent is not None else None
        if item is None:
            out.append(line)
            i += 1
            continue
        item_indent = len(item.group(1))
        block = [item.group(3)]
        j = i + 1
        while j < len(lines) and (not lines[j].strip() or
                                  len(lines[j]) - len(lines[j].lstrip()) > item_indent):
            block.append(lines[j])
            j += 1
        while len(block) > 1 and not block[-1].strip():
            block.pop()
            j -= 1
        for name in (n.strip() for n in item.group(2).split(",")):
            out.append(item.group(1) + name + block[0])
            out.extend(block[1:])
        i = j
    return "\n".join(out)


class SplitNameLists(Extension):
    """Apply :func:`split_name_lists` to every docstring once the object tree is built."""

    def on_object(self, *, obj, loader, **kwargs) -> None:
        docstring = getattr(obj, "docstring", None)
        if docstring is not None and "," in docstring.value:
            docstring.value = split_name_lists(docstring.value)
