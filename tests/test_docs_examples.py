"""Every ```python block of docs/embedding.md and docs/formats.md runs as it stands.

Each block is executed in a fresh namespace (the pages promise that every block is complete),
in a temporary working directory, so the guides cannot rot.
"""
import os
import pathlib
import re

import pytest

DOCS = pathlib.Path(__file__).resolve().parent.parent / "docs"
PAGES = ("embedding.md", "formats.md")
_BLOCK = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.S | re.M)


def python_blocks(text: str) -> list[str]:
  """The bodies of the ```python fenced blocks of a markdown text, in order."""
  return [m.group(1) for m in _BLOCK.finditer(text)]


def _cases():
  for page in PAGES:
    text = (DOCS / page).read_text()
    for m in _BLOCK.finditer(text):
      line = text[:m.start(1)].count("\n") + 1  # the block's first line in the file
      yield pytest.param(page, line, m.group(1), id=f"{page}:{line}")


def test_pages_have_examples():
  for page in PAGES:
    assert len(python_blocks((DOCS / page).read_text())) >= (4 if page == "embedding.md" else 1), page


def test_block_extraction():
  text = "a\n```python\nx = 1\n```\n```bash\nls\n```\n```python\ny = 2\n```\n"
  assert python_blocks(text) == ["x = 1\n", "y = 2\n"]


@pytest.mark.parametrize("page,line,block", list(_cases()))
def test_example_runs(page, line, block, tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  # Padded so that tracebacks give the line numbers of the markdown file.
  code = compile("\n" * (line - 1) + block, str(DOCS / page), "exec")
  namespace = {"__name__": f"docs_example_{os.path.splitext(page)[0]}_{line}"}
  exec(code, namespace)  # noqa: S102 (the repository's own documentation)
