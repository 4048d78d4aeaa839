"""The tokens of a C99 text as a compiler sees them, for comparing the shape of generated C.

``shape(text)`` is the text's token sequence with every comment dropped and every literal
(number, string, character) replaced by its kind, keeping line ends (they end preprocessor
directives): two generated files with equal shapes differ only in their data. It follows
the first translation phases of C99 (5.1.1.2) that could hide code from a simpler reader:
trigraphs (``??/`` is a backslash), line splices (backslash-newline), then comments and
literals. Anything it does not know (an unterminated comment or string, a stray ``@`` or
backslash) is its own ``<unknown>`` token, so it can only make shapes differ.

``runtime.controllers.c_policy`` compares a generated folder's shape with the shipped C's
before compiling it, and the generator's property test compares the C of hostile models
with the C of the clean one.
"""

from __future__ import annotations

import re

TRIGRAPHS = {"??=": "#", "??(": "[", "??/": "\\", "??)": "]", "??'": "^", "??<": "{", "??!": "|", "??>": "}",
             "??-": "~"}
"""C99 5.2.1.1: replaced before anything else (gcc -std=c99 does)."""

_TOKEN = re.compile(r"""
  (?P<comment>/\*.*?\*/|//[^\n]*)
| (?P<string>L?"(?:[^"\\\n]|\\.)*")
| (?P<char>L?'(?:[^'\\\n]|\\.)+')
| (?P<number>\.?[0-9](?:[eEpP][+-]|[0-9A-Za-z_.])*)
| (?P<ident>[A-Za-z_][A-Za-z0-9_]*)
| (?P<punct>%:%:|\.\.\.|<<=|>>=|->|\+\+|--|<<|>>|<=|>=|==|!=|&&|\|\||[*/%+\-&|^]=|\#\#|<:|:>|<%|%>|%:
           |[\[\](){}.&*+\-~!/%<>^|?:;=,\#])
| (?P<newline>\n)
| (?P<space>[ \t\f\v\r]+)
| (?P<other>.)
""", re.S | re.X)

NUMBER, STRING, CHAR, NEWLINE, UNKNOWN = "<number>", "<string>", "<char>", "<newline>", "<unknown>"


def translated(text: str) -> str:
    """Translation phases 1-2: trigraphs replaced, backslash-newlines removed."""
    text = re.sub(r"\?\?[=(/)'<!>-]", lambda m: TRIGRAPHS[m.group(0)], text)
    return text.replace("\\\n", "")


def is_number(token: str) -> bool:
    return token[:1].isdigit() or (token[:1] == "." and token[1:2].isdigit())


def shape(text: str, numbers: bool = False) -> list[str]:
    """The tokens of ``text`` outside comments, literals as their kinds, runs of line ends as one.
    ``numbers``: keep each number as written (else ``<number>``)."""
    out: list[str] = []
    for m in _TOKEN.finditer(translated(text)):
        kind = m.lastgroup
        if kind in ("comment", "space"):
            continue
        if kind == "newline":
            if out and out[-1] != NEWLINE:
                out.append(NEWLINE)
            continue
        if kind == "number" and numbers:
            out.append(m.group(0))
            continue
        out.append({"number": NUMBER, "string": STRING, "char": CHAR, "other": UNKNOWN}.get(kind, m.group(0)))
    return out


def without_defined_numbers(tokens: list[str]) -> list[str]:
    """``tokens`` with the value of each ``#define NAME 12`` or ``#define NAME (-1.5e+00f)`` as ``<number>``:
    the numbers a generated file may differ in, beside its tables."""
    out = list(tokens)
    for i in range(len(out) - 3):
        if out[i] == "#" and out[i + 1] == "define" and (i == 0 or out[i - 1] == NEWLINE):
            j = i + 3
            if j < len(out) and is_number(out[j]):
                out[j] = NUMBER
            elif out[j:j + 2] == ["(", "-"] and j + 3 < len(out) and is_number(out[j + 2]) and out[j + 3] == ")":
                out[j + 2] = NUMBER
    return out


def without_tables(tokens: list[str]) -> list[str]:
    """``tokens`` with every table of numbers (``= { 1, -2, {3, 4} }``: numbers, commas, minus signs,
    braces and line ends only) replaced by one ``<table>``: the shape of a model's C, whatever the
    size of its layers."""
    allowed = {NUMBER, ",", "-", "{", "}", NEWLINE}
    out: list[str] = []
    i = 0
    while i < len(tokens):
        if tokens[i] == "{" and out and out[-1] == "=":
            depth, j = 0, i
            while j < len(tokens) and (tokens[j] in allowed or is_number(tokens[j])):
                depth += {"{": 1, "}": -1}.get(tokens[j], 0)
                j += 1
                if depth == 0:
                    break
            if depth == 0 and j > i:
                out.append("<table>")
                i = j
                continue
        out.append(tokens[i])
        i += 1
    return out
