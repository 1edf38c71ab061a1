"""MkDocs hook: render Sphinx roles left in docstrings (``:class:`~a.b.C``` and friends).

The package's docstrings use Sphinx cross-reference roles. mkdocstrings renders them as the
role name followed by inline code (``:class:<code>~a.b.C</code>``); this hook drops the role
name and, as Sphinx does for a leading ``~``, keeps only the last dotted component.
"""

from __future__ import annotations

import re

_ROLE = re.compile(r":(?:py:)?(?:class|func|meth|data|mod|attr|exc|obj|const):<code>(~?)([^<]+)</code>")


def render_roles(html: str) -> str:
    """Replace ``:role:<code>~a.b.C</code>`` by ``<code>C</code>`` (full path without ``~``)."""

    def repl(m: re.Match) -> str:
        target = m.group(2)
        if m.group(1):
            target = target.rsplit(".", 1)[-1]
        return f"<code>{target}</code>"

    return _ROLE.sub(repl, html)


def on_page_content(html, page, config, files):
    return render_roles(html)
