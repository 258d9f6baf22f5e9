"""Markdown -> standalone HTML5 for the subset our generated reports use (report.md,
poles.md): ATX headings with GitHub-style ids, paragraphs, pipe tables, bullet lists,
image lines as <figure>, code spans/blocks, **bold**, *italic*, links. No paper equation;
stdlib only. `python -m tools.markdown_html FILE.md [OUT.html]`."""

from __future__ import annotations

import html
import re
import sys
from pathlib import Path

CSS = """body{max-width:62rem;margin:2rem auto;padding:0 1rem;font:16px/1.5 system-ui,sans-serif;color:#222}
table{border-collapse:collapse;margin:1rem 0;display:block;overflow-x:auto}
th,td{border:1px solid #bbb;padding:.2rem .5rem}th{background:#f0f0f0}
td.num{text-align:right;font-variant-numeric:tabular-nums}
img{max-width:100%}figure{margin:1rem 0}figcaption{color:#555;font-size:.9em}
pre{background:#f6f6f6;padding:.5rem;overflow-x:auto}code{font-family:ui-monospace,monospace}"""

_HEADING = re.compile(r"^ {0,3}(#{1,6})(?:[ \t]+(.*?))?[ \t]*$")
_FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})\s*([^`\s]*)")
_IMAGE_LINE = re.compile(r"^ {0,3}!\[([^\]]*)\]\(([^)\s]+)\)\s*$")
_ITEM = re.compile(r"^( *)[-*+] +(.*)$")
_HR = re.compile(r"^ {0,3}([-*_])(?: *\1){2,} *$")
_SEP = re.compile(r"^ *\|? *:?-+:? *(?:\| *:?-+:? *)*\|? *$")
_NUM = re.compile(r"^[-+]?\d[\d.]*(?:e[-+]?\d+)?(?:[-+]\d[\d.]*(?:e[-+]?\d+)?j)?(?: \([^()]*\))?$")
_INLINE = re.compile(
    r"\\(?P<esc>[\\`*_\[\]()#|!<>-])"
    r"|(?P<ticks>`+)(?P<code>.+?)(?P=ticks)"
    r"|!\[(?P<alt>[^\]]*)\]\((?P<src>[^)\s]+)\)"
    r"|\[(?P<text>[^\]]+)\]\((?P<url>[^)\s]+)\)"
    r"|\*\*(?P<bold>[^\s*](?:.*?[^\s])?)\*\*"
    r"|(?<![\w*\\])\*(?P<em>[^\s*](?:[^*]*?[^\s*])?)\*(?![\w*])", re.S)


def esc(text: str) -> str:
    """Escape &, <, > and " (attributes are always double-quoted)."""
    return html.escape(text, quote=False).replace('"', "&quot;")


def inline(text: str) -> str:
    """Inline markup -> HTML; everything that is not markup is escaped."""
    out, pos = [], 0
    for m in _INLINE.finditer(text):
        out.append(esc(text[pos:m.start()]))
        pos = m.end()
        if m["esc"] is not None:
            out.append(esc(m["esc"]))
        elif m["code"] is not None:
            code = m["code"]
            if len(code) > 2 and code[0] == code[-1] == " ":
                code = code[1:-1]
            out.append(f"<code>{esc(code)}</code>")
        elif m["src"] is not None:
            out.append(f'<img src="{esc(m["src"])}" alt="{esc(m["alt"])}">')
        elif m["url"] is not None:
            out.append(f'<a href="{esc(m["url"])}">{inline(m["text"])}</a>')
        elif m["bold"] is not None:
            out.append(f"<strong>{inline(m['bold'])}</strong>")
        else:
            out.append(f"<em>{inline(m['em'])}</em>")
    out.append(esc(text[pos:]))
    return "".join(out)


def plain(text: str) -> str:
    """The visible text of inline markup (for ids, alt text and the title)."""
    return html.unescape(re.sub(r"<[^>]*>", "", inline(text)))


def slug(text: str, seen: dict[str, int]) -> str:
    """GitHub's anchor rule: lower case, drop punctuation but - and _, spaces -> '-';
    a repeated slug gets -1, -2, ..."""
    base = re.sub(r"[^\w\- ]", "", plain(text).strip().lower()).replace(" ", "-") or "section"
    n = seen.get(base, 0)
    seen[base] = n + 1
    return base if n == 0 else f"{base}-{n}"


def _cells(line: str) -> list[str]:
    s = line.strip()
    s = s[1:] if s.startswith("|") else s
    s = s[:-1] if s.endswith("|") and not s.endswith("\\|") else s
    return [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", s)]


def _is_table(lines: list[str], i: int) -> bool:
    return "|" in lines[i] and i + 1 < len(lines) and "|" in lines[i + 1] and bool(_SEP.match(lines[i + 1]))


def _table(header: str, sep: str, body: list[str]) -> str:
    aligns = []
    for c in _cells(sep):
        left, right = c.startswith(":"), c.endswith(":")
        aligns.append("center" if left and right else "right" if right else "left" if left else "")
    ncol = len(aligns)

    def row(cells: list[str], tag: str) -> str:
        cells = (cells + [""] * ncol)[:ncol]
        out = []
        for c, a in zip(cells, aligns):
            attr = f' style="text-align:{a}"' if a else (' class="num"' if tag == "td" and _NUM.match(c) else "")
            out.append(f"<{tag}{attr}>{inline(c)}</{tag}>")
        return "<tr>" + "".join(out) + "</tr>"

    rows = "\n".join(row(_cells(b), "td") for b in body)
    return f"<table>\n<thead>{row(_cells(header), 'th')}</thead>\n<tbody>\n{rows}\n</tbody>\n</table>"


def _list(items: list[tuple[int, str]]) -> str:
    """items: (indent, text); items indented deeper than the one before nest under it."""
    out, i = ["<ul>"], 0
    while i < len(items):
        indent, text = items[i]
        j = i + 1
        while j < len(items) and items[j][0] > indent:
            j += 1
        out.append(f"<li>{inline(text)}{_list(items[i + 1:j]) if j > i + 1 else ''}</li>")
        i = j
    return "\n".join(out + ["</ul>"])


def _starts_block(lines: list[str], i: int) -> bool:
    s = lines[i]
    return bool(_HEADING.match(s) or _FENCE.match(s) or _IMAGE_LINE.match(s) or _HR.match(s)
                or (_ITEM.match(s) and len(_ITEM.match(s)[1]) < 4) or _is_table(lines, i))


def body_html(markdown_text: str) -> str:
    lines = [ln.expandtabs(4).rstrip() for ln in markdown_text.splitlines()]
    out: list[str] = []
    seen: dict[str, int] = {}
    i, n = 0, len(lines)
    while i < n:
        line = lines[i]
        if not line.strip():
            i += 1
        elif m := _FENCE.match(line):
            fence, lang, i = m[1], m[2], i + 1
            start = i
            while i < n and not lines[i].lstrip().startswith(fence):
                i += 1
            cls = f' class="language-{esc(lang)}"' if lang else ""
            out.append(f"<pre><code{cls}>{esc(chr(10).join(lines[start:i]))}</code></pre>")
            i += 1
        elif line.startswith("    "):  # indented code block
            start = i
            while i < n and (lines[i].startswith("    ") or not lines[i].strip()):
                i += 1
            while not lines[i - 1].strip():
                i -= 1
            out.append(f"<pre><code>{esc(chr(10).join(s[4:] for s in lines[start:i]))}</code></pre>")
        elif m := _HEADING.match(line):
            level, text = len(m[1]), re.sub(r"[ \t]+#+$", "", m[2] or "")
            out.append(f'<h{level} id="{esc(slug(text, seen))}">{inline(text)}</h{level}>')
            i += 1
        elif m := _IMAGE_LINE.match(line):
            caption = f"<figcaption>{inline(m[1])}</figcaption>" if m[1] else ""
            out.append(f'<figure><img src="{esc(m[2])}" alt="{esc(plain(m[1]))}">{caption}</figure>')
            i += 1
        elif _HR.match(line):
            out.append("<hr>")
            i += 1
        elif _is_table(lines, i):
            header, sep, i = lines[i], lines[i + 1], i + 2
            start = i
            while i < n and lines[i].strip() and "|" in lines[i]:
                i += 1
            out.append(_table(header, sep, lines[start:i]))
        elif m := _ITEM.match(line):
            items: list[tuple[int, str]] = []
            while i < n:
                if m := _ITEM.match(lines[i]):
                    items.append((len(m[1]), m[2].strip()))
                elif items and lines[i].startswith("  ") and lines[i].strip():  # continuation
                    items[-1] = (items[-1][0], items[-1][1] + "\n" + lines[i].strip())
                elif not lines[i].strip() and i + 1 < n and (
                        _ITEM.match(lines[i + 1]) or lines[i + 1].startswith("  ")):
                    pass  # a blank line inside the list
                else:
                    break
                i += 1
            out.append(_list(items))
        else:  # paragraph: consecutive lines up to a blank line or another block
            start, i = i, i + 1
            while i < n and lines[i].strip() and not _starts_block(lines, i):
                i += 1
            out.append("<p>" + inline("\n".join(s.strip() for s in lines[start:i])) + "</p>")
    return "\n".join(out)


def render(markdown_text: str, title: str) -> str:
    """A complete HTML5 document for markdown_text."""
    return ('<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
            '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
            f"<title>{esc(title)}</title>\n<style>\n{CSS}\n</style>\n</head>\n<body>\n"
            f"{body_html(markdown_text)}\n</body>\n</html>\n")


def write_html(md_path: Path, html_path: Path | None = None) -> Path:
    """md_path -> html_path (default: md_path with .html), titled by its first heading.
    Relative image paths are kept, so the HTML belongs next to the .md."""
    md_path = Path(md_path)
    html_path = Path(html_path) if html_path is not None else md_path.with_suffix(".html")
    text = md_path.read_text(encoding="utf-8")
    first = next((m[2] for ln in text.splitlines() if (m := _HEADING.match(ln)) and m[2]), None)
    html_path.write_text(render(text, plain(first) if first else md_path.stem), encoding="utf-8")
    return html_path


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit("usage: python -m tools.markdown_html FILE.md [OUT.html]")
    print(f"wrote {write_html(Path(sys.argv[1]), Path(sys.argv[2]) if len(sys.argv) == 3 else None)}")
