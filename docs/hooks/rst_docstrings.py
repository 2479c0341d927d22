"""A griffe extension: the project's docstrings are written in reStructuredText (Sphinx roles, ``literals``,
``::`` blocks, simple tables); mkdocstrings renders Markdown. This turns the RST constructs they use
into their Markdown equivalents before rendering, so the API pages read as the source does.

Loaded by mkdocs.yml (``extensions: [docs/hooks/rst_docstrings.py:RstToMarkdown]``); the conversion,
:func:`rst_to_markdown`, is a plain function that tests can call without MkDocs.
"""

from __future__ import annotations

import re
import textwrap

_BORDER = re.compile(r"^\s*=+( +=+)+\s*$")
_ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|data|attr|obj|exc|const|ref|doc|term):`([^`]+)`")


def _role(match: re.Match) -> str:
    target = match.group(1)
    explicit = re.match(r"(.+?)\s*<(.+)>$", target)
    if explicit:
        return f"`{explicit.group(1)}`"
    if target.startswith("~"):
        target = target.lstrip("~.").rsplit(".", 1)[-1]
    return f"`{target.lstrip('.')}`"


def _inline(line: str) -> str:
    line = _ROLE.sub(_role, line)
    return re.sub(r"``(.+?)``", r"`\1`", line)


def rst_to_markdown(text: str) -> str:
    """``text`` with Sphinx roles, double-backtick literals, ``::`` literal blocks and simple tables as Markdown."""
    lines = text.split("\n")
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        if _BORDER.match(line):
            # a simple table: top border, header, border, rows, bottom border
            borders, j = 0, i
            while j < len(lines) and (lines[j].strip() or borders < 3):
                borders += bool(_BORDER.match(lines[j]))
                j += 1
                if borders == 3:
                    break
            block = textwrap.dedent("\n".join(lines[i:j])).replace("``", "")
            out += ["```text", *block.split("\n"), "```"]
            i = j
            continue
        if line.rstrip().endswith("::") and not line.strip().startswith(".."):
            # a literal block follows: the indented lines after a blank one
            j = i + 1
            while j < len(lines) and not lines[j].strip():
                j += 1
            indent = len(line) - len(line.lstrip())
            k = j
            while k < len(lines) and (not lines[k].strip() or len(lines[k]) - len(lines[k].lstrip()) > indent):
                k += 1
            while k > j and not lines[k - 1].strip():
                k -= 1
            if k > j:
                head = line.rstrip()[:-2].rstrip()
                if head.strip():
                    out.append(_inline(head + ":"))
                out += ["", "```text", *textwrap.dedent("\n".join(lines[j:k])).split("\n"), "```", ""]
                i = k
                continue
        out.append(_inline(line))
        i += 1
    return "\n".join(out)


try:
    import griffe
except ImportError:  # the docs extra is not installed: the conversion alone is still usable
    griffe = None

if griffe is not None:

    class RstToMarkdown(griffe.Extension):
        """Converts every loaded object's docstring (see :func:`rst_to_markdown`)."""

        def on_instance(self, *, node, obj, agent, **kwargs) -> None:
            if obj.docstring is not None:
                obj.docstring.value = rst_to_markdown(obj.docstring.value)
