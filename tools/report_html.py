"""Markdown -> standalone HTML5 for the generated reports (`nctf report`'s report.md),
by markdown-it-py (CommonMark with pipe tables) and mdit-py-plugins' heading anchors, each image captioned by its alt text;
the optional extra `report` of pyproject.toml. `python -m tools.report_html FILE.md [OUT.html]`."""

from __future__ import annotations

import html
import sys
from pathlib import Path

CSS = """body{max-width:62rem;margin:2rem auto;padding:0 1rem;font:16px/1.5 system-ui,sans-serif;color:#222}
table{border-collapse:collapse;margin:1rem 0;display:block;overflow-x:auto}
th,td{border:1px solid #bbb;padding:.2rem .5rem}th{background:#f0f0f0}
img{max-width:100%}.caption{color:#555;font-size:.9em}
pre{background:#f6f6f6;padding:.5rem;overflow-x:auto}code{font-family:ui-monospace,monospace}"""


def _markdown_it():
    try:
        from markdown_it import MarkdownIt
        from mdit_py_plugins.anchors import anchors_plugin
    except ImportError as exc:  # the optional extra is not installed
        raise SystemExit(f"the report's HTML needs the 'report' extra (pip install 'nctf-stage[report]'): {exc}")
    # raw HTML in the source is escaped, not passed through (our reports have none); HTML5 void
    # elements (<img>, not <img />)
    md = MarkdownIt("commonmark", {"html": False, "xhtmlOut": False}).enable("table").use(anchors_plugin, max_level=6)
    md.add_render_rule("image", _captioned_image)
    return md


def _captioned_image(self, tokens, idx, options, env) -> str:
    """markdown-it's own <img>, followed by its alt text as a visible caption (the
    figure captions of the report are the alt texts)."""
    img = self.image(tokens, idx, options, env)
    caption = html.escape(self.renderInlineAsText(tokens[idx].children or [], options, env))
    return f'{img}<br><span class="caption">{caption}</span>' if caption else img


def slug(text: str) -> str:
    """The id markdown-it's anchors plugin gives a heading of this text (first occurrence):
    for links to a heading, e.g. a table of contents."""
    from mdit_py_plugins.anchors.index import slugify
    return slugify(text)


def body_html(markdown_text: str) -> str:
    return _markdown_it().render(markdown_text)


def render(markdown_text: str, title: str) -> str:
    """A complete HTML5 document for markdown_text."""
    return ('<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
            '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
            f"<title>{html.escape(title)}</title>\n<style>\n{CSS}\n</style>\n</head>\n<body>\n"
            f"{body_html(markdown_text)}</body>\n</html>\n")


def _title(markdown_text: str) -> str | None:
    """The plain text of the first heading."""
    tokens = _markdown_it().parse(markdown_text)
    for i, tok in enumerate(tokens):
        if tok.type == "heading_open":
            inline = tokens[i + 1]
            return "".join(c.content for c in inline.children or [] if c.type in ("text", "code_inline")) or None
    return None


def write_html(md_path: Path, html_path: Path | None = None) -> Path:
    """md_path -> html_path (default: md_path with .html), titled by its first heading.
    Relative image paths are kept, so the HTML belongs next to the .md."""
    md_path = Path(md_path)
    html_path = Path(html_path) if html_path is not None else md_path.with_suffix(".html")
    text = md_path.read_text(encoding="utf-8")
    html_path.write_text(render(text, _title(text) or md_path.stem), encoding="utf-8")
    return html_path


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit("usage: python -m tools.report_html FILE.md [OUT.html]")
    print(f"wrote {write_html(Path(sys.argv[1]), Path(sys.argv[2]) if len(sys.argv) == 3 else None)}")
