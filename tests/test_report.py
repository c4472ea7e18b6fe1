"""gacl_jax.report: one self-contained page, text escaped, every image inlined (no browser here;
test_experiments.py opens reproduce.py's report in Chromium where one is installed)."""
import base64
import html.parser
import re

import numpy as np
import pytest

from gacl_jax import report


class _Tags(html.parser.HTMLParser):
    """Every start tag with its attributes, and the text outside tags."""

    def __init__(self):
        super().__init__()
        self.tags, self.text = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data):
        self.text.append(data)


def _images(tmp_path):
    from PIL import Image

    png, gif = tmp_path / "curve.png", tmp_path / "rollout.gif"
    Image.fromarray(np.full((6, 8, 3), 200, np.uint8)).save(png)
    frames = [Image.fromarray(np.full((4, 5, 3), v, np.uint8)) for v in (0, 255)]
    frames[0].save(gif, save_all=True, append_images=frames[1:], duration=100, loop=0)
    return png, gif


def test_the_page_escapes_text_and_inlines_every_image(tmp_path):
    pytest.importorskip("PIL")
    png, gif = _images(tmp_path)
    hostile = '<script>alert("x")</script> & co'
    sections = [(f"nav {hostile}", [report.Table(f"Main {hostile}", ["method", "success"],
                                                 [["Base RL", "0.500 ± 0.100"], [hostile, "1"]]),
                                    report.Image(f"curve {hostile}", png)]),
                ("Rollouts", [report.Image("nav: the student", gif)])]
    page = report.write_html(tmp_path / "page.html", f"Title {hostile}", sections).read_text(encoding="utf-8")

    assert "<script" not in page and "alert(&quot;x&quot;)" in page and "&amp; co" in page
    parser = _Tags()
    parser.feed(page)
    text = "".join(parser.text)
    for shown in (f"Title {hostile}", f"nav {hostile}", f"Main {hostile}", "Rollouts", "0.500 ± 0.100",
                  "nav: the student"):
        assert shown in text, shown  # the escaped text reads back as written
    tags = [tag for tag, _ in parser.tags]
    assert tags.count("h2") == 2 and tags.count("table") == 1 and tags.count("td") == 4 and tags.count("th") == 2
    images = [attrs for tag, attrs in parser.tags if tag == "img"]
    assert [attrs["alt"] for attrs in images] == [f"curve {hostile}", "nav: the student"]
    for attrs, path, media in zip(images, (png, gif), ("image/png", "image/gif")):
        prefix = f"data:{media};base64,"
        assert attrs["src"].startswith(prefix) and base64.b64decode(attrs["src"][len(prefix):]) == path.read_bytes()
    # nothing outside the page: no link, script, font or address; the policy allows data: images only
    assert not {"link", "script", "iframe", "object", "embed", "video", "audio"} & set(tags)
    assert not re.search(r"https?:|file:|url\(|@import", page)
    policy = next(attrs["content"] for tag, attrs in parser.tags if attrs.get("http-equiv") == "Content-Security-Policy")
    assert policy == report.POLICY and "default-src 'none'" in policy and "img-src data:" in policy


def test_tables_read_the_same_as_markdown_and_check_their_rows(tmp_path):
    t = report.Table("Main", ["policy", "seeds"], [["a", "1"], ["b", "2"]])
    assert t.markdown() == "| policy | seeds |\n| --- | --- |\n| a | 1 |\n| b | 2 |"
    with pytest.raises(ValueError, match=r"table 'Bad': rows \[1\] do not have 2 cells"):
        report.Table("Bad", ["policy", "seeds"], [["a", "1"], ["b"]])
    with pytest.raises(ValueError, match="cannot inline a .txt file"):
        report.write_html(tmp_path / "p.html", "t", [("s", [report.Image("notes", tmp_path / "notes.txt")])])
    with pytest.raises(TypeError, match="items are Table or Image, got str"):
        report.write_html(tmp_path / "p.html", "t", [("s", ["a paragraph"])])
