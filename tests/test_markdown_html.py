"""tools/markdown_html: the HTML is parsed back (stdlib HTMLParser) into a small tree and
its structure is asserted: balanced tags, table shape, escaping, ids, lists, figures."""

from __future__ import annotations

import re
from html.parser import HTMLParser
from pathlib import Path

import pytest

from tools.markdown_html import body_html, render, write_html

REPO = Path(__file__).resolve().parents[1]
VOID = {"meta", "img", "br", "hr", "link", "input"}


class Node:
    def __init__(self, tag: str, attrs: dict[str, str | None], parent: Node | None):
        self.tag, self.attrs, self.parent, self.children = tag, attrs, parent, []

    def all(self, tag: str) -> list[Node]:
        """Descendants with this tag, document order."""
        out = []
        for c in self.children:
            if isinstance(c, Node):
                out += ([c] if c.tag == tag else []) + c.all(tag)
        return out

    def kids(self, tag: str) -> list[Node]:
        return [c for c in self.children if isinstance(c, Node) and c.tag == tag]

    def text(self) -> str:
        return "".join(c if isinstance(c, str) else c.text() for c in self.children)


class TreeBuilder(HTMLParser):
    """Fails on any end tag that does not close the innermost open element."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.root = self.cur = Node("#root", {}, None)
        self.decl = None

    def handle_decl(self, decl):
        self.decl = decl

    def handle_starttag(self, tag, attrs):
        node = Node(tag, dict(attrs), self.cur)
        self.cur.children.append(node)
        if tag not in VOID:
            self.cur = node

    def handle_startendtag(self, tag, attrs):
        self.cur.children.append(Node(tag, dict(attrs), self.cur))

    def handle_endtag(self, tag):
        assert tag not in VOID, f"end tag for void element </{tag}>"
        assert self.cur.tag == tag, f"</{tag}> closes <{self.cur.tag}>"
        self.cur = self.cur.parent

    def handle_data(self, data):
        self.cur.children.append(data)


def parse(html_text: str) -> Node:
    b = TreeBuilder()
    b.feed(html_text)
    b.close()
    assert b.cur is b.root, f"unclosed <{b.cur.tag}>"
    return b.root


def body(md: str) -> Node:
    return parse(body_html(md))


def test_document_is_standalone_html5_with_escaped_title():
    doc = render("# Hi\n\ntext\n", "a < b & c")
    tree = parse(doc)
    assert doc.startswith("<!DOCTYPE html>")
    (html_el,) = tree.kids("html")
    head, bod = html_el.kids("head") + html_el.kids("body")
    assert any(m.attrs.get("charset") == "utf-8" for m in head.kids("meta"))
    assert head.kids("title")[0].text() == "a < b & c"
    assert "<title>a &lt; b &amp; c</title>" in doc
    css = head.kids("style")[0].text()
    assert "max-width" in css and "img{max-width:100%}" in css and "border" in css
    assert [h.text() for h in bod.all("h1")] == ["Hi"]


def test_table_2_rows_3_columns_with_empty_cells_and_padding():
    md = "| a | b | c |\n|---|---|---|\n| 1 |  | 3 |\n| x | y |\n\nafter\n"
    tree = body(md)
    (table,) = tree.all("table")
    (thead,), (tbody,) = table.kids("thead"), table.kids("tbody")
    assert [th.text() for th in thead.all("th")] == ["a", "b", "c"]
    rows = tbody.kids("tr")
    assert len(rows) == 2
    assert [[td.text() for td in r.kids("td")] for r in rows] == [["1", "", "3"], ["x", "y", ""]]
    assert [p.text() for p in tree.all("p")] == ["after"]  # the table ended at the blank line


def test_table_alignment_numeric_cells_and_escaped_pipe():
    md = "| l | c | r | n |\n|:---|:---:|---:|---|\n| a | b | c | 1.5e-07 (0.2) |\n| p \\| q | | | text |\n"
    table = body(md).all("table")[0]
    ths = table.all("th")
    assert [th.attrs.get("style") for th in ths] == ["text-align:left", "text-align:center", "text-align:right", None]
    r1, r2 = table.all("tbody")[0].kids("tr")
    assert r1.kids("td")[1].attrs["style"] == "text-align:center"
    assert r1.kids("td")[3].attrs.get("class") == "num" and r2.kids("td")[3].attrs.get("class") is None
    assert r2.kids("td")[0].text() == "p | q" and len(r2.kids("td")) == 4


def test_escaping_in_table_cell_text_and_code():
    md = ("| h |\n|---|\n| a<b & c>d |\n\n"
          "x <script>alert(1)</script> & `<i>&` end\n\n"
          "```python\nif a < b and c > d: **not bold** & <tag>\n```\n\n"
          "    y = x<3>  # *not em*\n")
    html_text = body_html(md)
    tree = parse(html_text)
    assert tree.all("td")[0].text() == "a<b & c>d"
    assert "<td>a&lt;b &amp; c&gt;d</td>" in html_text
    assert not tree.all("script") and not tree.all("b") and not tree.all("i") and not tree.all("tag")
    assert tree.all("p")[0].all("code")[0].text() == "<i>&"
    pre_fenced, pre_indented = tree.all("pre")
    code = pre_fenced.kids("code")[0]
    assert code.attrs["class"] == "language-python"
    assert code.text() == "if a < b and c > d: **not bold** & <tag>"
    assert not pre_fenced.all("strong")
    assert pre_indented.kids("code")[0].text() == "y = x<3>  # *not em*"  # dedented 4 spaces
    assert not pre_indented.all("em")


def test_bold_italic_and_stars_that_are_not_emphasis():
    p = body("a **bold** b *it* c x*y*z e^* and 2 * 3 * 4 gain *drops* by **C1** **partly**.\n").all("p")[0]
    assert [s.text() for s in p.all("strong")] == ["bold", "C1", "partly"]
    assert [e.text() for e in p.all("em")] == ["it", "drops"]
    assert "x*y*z e^* and 2 * 3 * 4" in p.text()
    nested = body("**bold with *em* inside** and \\*literal\\*\n").all("p")[0]
    assert nested.all("strong")[0].all("em")[0].text() == "em"
    assert nested.text().endswith("*literal*") and len(nested.all("em")) == 1


def test_links_and_inline_code_protect_their_content():
    p = body("see [the *report*](results/report.md?a=1&b=2) and `a*b*c [x](y)`\n").all("p")[0]
    (a,) = p.all("a")
    assert a.attrs["href"] == "results/report.md?a=1&b=2" and a.text() == "the report"
    assert a.all("em")[0].text() == "report"
    assert p.all("code")[0].text() == "a*b*c [x](y)" and not p.all("code")[0].all("a")


def test_image_line_becomes_figure_with_relative_src():
    tree = body("text\n![Step <1 mm>](figures/a.png)\n\n![](figures/b.png)\n")
    assert [p.text() for p in tree.all("p")] == ["text"]
    f1, f2 = tree.all("figure")
    img = f1.kids("img")[0]
    assert img.attrs == {"src": "figures/a.png", "alt": "Step <1 mm>"}
    assert f1.kids("figcaption")[0].text() == "Step <1 mm>"
    assert f2.kids("img")[0].attrs["src"] == "figures/b.png" and not f2.kids("figcaption")


def test_headings_levels_and_unique_github_style_ids():
    md = "# Report\n## Results\n### Positioning (Tables 3, 4)\n#### `code` **x**\n## Results\n## Results ##\n#nohead\n"
    tree = body(md)
    hs = [(h.tag, h.attrs["id"], h.text()) for t in ("h1", "h2", "h3", "h4") for h in tree.all(t)]
    assert ("h1", "report", "Report") in hs
    assert ("h3", "positioning-tables-3-4", "Positioning (Tables 3, 4)") in hs
    assert ("h4", "code-x", "code x") in hs
    assert [h.attrs["id"] for h in tree.all("h2")] == ["results", "results-1", "results-2"]
    assert tree.all("h2")[2].text() == "Results"  # closing #s dropped
    assert tree.all("p")[0].text() == "#nohead"


def test_list_items_continuation_and_one_level_nesting():
    md = ("intro\n- first item\n  continued here\n- second **b**\n  - nested a\n  - nested b\n- third\n\n"
          "para after\n")
    tree = body(md)
    (ul,) = [u for u in tree.kids("ul")]
    items = ul.kids("li")
    assert len(items) == 3
    assert items[0].text() == "first item\ncontinued here"
    assert items[1].all("strong")[0].text() == "b"
    (sub,) = items[1].kids("ul")
    assert [li.text() for li in sub.kids("li")] == ["nested a", "nested b"]
    assert [p.text() for p in tree.kids("p")] == ["intro", "para after"]


def test_paragraphs_join_lines_and_split_at_blank_lines():
    tree = body("line one\nline two\n    still paragraph\n\nsecond\n---\nthird\n")
    assert [p.text() for p in tree.kids("p")] == ["line one\nline two\nstill paragraph", "second", "third"]
    assert len(tree.kids("hr")) == 1 and not tree.all("pre")


@pytest.mark.parametrize("rel", ["docs/results/report.md", "docs/analysis/poles.md"])
def test_generated_reports_tables_and_images_counted(rel):
    path = REPO / rel
    if not path.is_file():
        pytest.skip(f"{rel} not generated")
    md = path.read_text()
    tree = parse(render(md, "r"))
    lines = md.splitlines()
    tables = tree.all("table")
    assert len(tables) == sum(ln.startswith("|---") for ln in lines) > 0
    assert len(tree.all("img")) == md.count("![")
    for t in tables:  # every body row has the header's width
        ncol = len(t.all("th"))
        assert ncol > 0 and all(len(r.kids("td")) == ncol for r in t.kids("tbody")[0].kids("tr"))
    table_rows = sum(1 for ln in lines if ln.startswith("|")) - 2 * len(tables)
    assert sum(len(t.kids("tbody")[0].kids("tr")) for t in tables) == table_rows
    ids = [h.attrs["id"] for t in ("h1", "h2", "h3", "h4") for h in tree.all(t)]
    assert len(ids) == len(set(ids)) == sum(bool(re.match(r"#{1,4} ", ln)) for ln in lines)
    for img in tree.all("img"):
        src = img.attrs["src"]
        assert not src.startswith("/") and (path.parent / src).is_file()


def test_write_html_default_and_explicit_paths(tmp_path):
    md = tmp_path / "report.md"
    md.write_text("intro line\n\n# My *report*\n\n![fig](figures/a.png)\n", encoding="utf-8")
    out = write_html(md)
    assert out == tmp_path / "report.html"
    tree = parse(out.read_text(encoding="utf-8"))
    assert tree.all("title")[0].text() == "My report"
    assert tree.all("img")[0].attrs["src"] == "figures/a.png"
    other = write_html(md, tmp_path / "other.html")
    assert other.is_file() and other.name == "other.html"
    (tmp_path / "plain.md").write_text("no heading\n")
    assert parse(write_html(tmp_path / "plain.md").read_text()).all("title")[0].text() == "plain"
