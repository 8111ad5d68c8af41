"""Templates of what an export writes (`templates/` beside this module): their `__DATAGEN_<NAME>__`
placeholders and `fill`, which refuses a missing or a leftover one."""
from __future__ import annotations

import functools
import importlib.resources
import re



PLACEHOLDER = "__DATAGEN_"  # what every placeholder starts with; none is left in a filled template
# a placeholder line (`# __DATAGEN_X__` alone on its line, a comment wherever it stands), or a placeholder
# anywhere else (a name such as `width = __DATAGEN_WIDTH__`, or a token inside a string or a comment)
_PLACEHOLDERS = re.compile(r"^[ \t]*# __DATAGEN_(?P<line>[A-Z0-9]+(?:_[A-Z0-9]+)*)__\n"
                           r"|__DATAGEN_(?P<inline>[A-Z0-9]+(?:_[A-Z0-9]+)*)__", re.MULTILINE)


@functools.cache
def template(name: str) -> str:
    """The text of `templates/NAME` (package data of datagen.export)."""
    return (importlib.resources.files(__package__) / "templates" / name).read_text(encoding="utf-8")


def template_names() -> list[str]:
    """Every Python template shipped beside this module (the texts' end in .md and .txt)."""
    return sorted(p.name for p in (importlib.resources.files(__package__) / "templates").iterdir()
                  if p.name.endswith(".py"))


def placeholders(text: str) -> dict[str, str]:
    """The placeholders of a template: NAME -> "line" or "inline"."""
    out: dict[str, str] = {}
    for m in _PLACEHOLDERS.finditer(text):
        kind = "line" if m["line"] else "inline"
        key = m["line"] or m["inline"]
        if out.setdefault(key, kind) != kind:
            raise ValueError(f"placeholder __DATAGEN_{key}__ is used both as a line and inside a line")
    return out


def fill(text: str, **values: str | list[str]) -> str:
    """`text` (a template) with its placeholders replaced, each keyword naming one without the
    `__DATAGEN_`/`__` around it: `fill(t, NAME="dgtiny")` for `__DATAGEN_NAME__`.

    A placeholder inside a line is replaced by its value, a str, as it stands (write `"__DATAGEN_NAME__"`
    for a string, `__DATAGEN_WIDTH__` for a Python expression); a placeholder line, `# __DATAGEN_X__` alone
    on its line, is replaced with the lines of its value, a list of str (each written as it stands, with a
    newline; an empty list drops the line). Raises ValueError for a placeholder of the template that has no
    value, a value for a placeholder it does not have, a value of the wrong kind, or a value that holds a
    placeholder itself: nothing `__DATAGEN_` is left in what it returns."""
    kinds = placeholders(text)
    missing, unknown = sorted(set(kinds) - set(values)), sorted(set(values) - set(kinds))
    if missing or unknown:
        raise ValueError(f"template placeholders without a value: {missing or 'none'}; "
                         f"values for no placeholder of the template: {unknown or 'none'}")
    for key, v in values.items():
        if kinds[key] == "line" and not (isinstance(v, list) and all(isinstance(ln, str) for ln in v)):
            raise ValueError(f"__DATAGEN_{key}__ is a placeholder line: its value must be a list of lines")
        if kinds[key] == "inline" and not isinstance(v, str):
            raise ValueError(f"__DATAGEN_{key}__ stands inside a line: its value must be a str, got {type(v).__name__}")
        if PLACEHOLDER in "".join(v):
            raise ValueError(f"the value of __DATAGEN_{key}__ holds a placeholder: {v!r}")

    def sub(m: re.Match) -> str:
        if m["line"]:
            return "".join(ln + "\n" for ln in values[m["line"]])
        return values[m["inline"]]
    out = _PLACEHOLDERS.sub(sub, text)
    if PLACEHOLDER in out:  # spelt otherwise than NAME in capitals, digits and single underscores
        bad = next(ln for ln in out.splitlines() if PLACEHOLDER in ln)
        raise ValueError(f"template holds a malformed placeholder: {bad.strip()!r}")
    return out
