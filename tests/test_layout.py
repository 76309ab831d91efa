"""The library's layout: its parts import only the parts below them, and functions fit on a screen.

Read from the source (ast), so lazy imports inside functions count too. The layers, lowest
first; a module may import its own part and any part of a lower layer, never a higher one.
"""
import ast
import os
import re

import pytest

ROOT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "ppguide_jax")

LAYERS = (
    ("runtime", "checkpoint", "settings"),
    ("diffusion",),
    ("mil",),
    ("guidance",),
    ("envs",),
    ("rollout",),
    ("data",),
    ("analysis",),
    ("evaluate",),
    ("config", "sections"),
    ("report", "video"),
    ("pipeline",),
    ("table",),
)
LAYER = {part: i for i, parts in enumerate(LAYERS) for part in parts}
MAX_FUNCTION_LINES = 80


def _modules():
  for d, _, files in os.walk(ROOT):
    for f in files:
      if f.endswith(".py"):
        path = os.path.join(d, f)
        rel = os.path.relpath(path, ROOT)
        yield rel, ast.parse(open(path).read(), path)


def _part(rel: str) -> str:
  """The library part of a module path relative to ppguide_jax/ ("rollout/lanes.py" -> "rollout")."""
  return rel.split(os.sep)[0].removesuffix(".py")


def _imported_parts(tree) -> set:
  parts = set()
  for node in ast.walk(tree):
    names = []
    if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
      if node.module == "ppguide_jax":
        names = [f"ppguide_jax.{a.name}" for a in node.names]
      else:
        names = [node.module]
    elif isinstance(node, ast.Import):
      names = [a.name for a in node.names]
    parts.update(n.split(".")[1] for n in names if n.startswith("ppguide_jax.") and len(n.split(".")) > 1)
  return parts


def test_every_part_has_a_layer():
  parts = {_part(rel) for rel, _ in _modules()} - {"__init__"}
  assert parts <= set(LAYER), f"parts without a layer: {sorted(parts - set(LAYER))}"


def test_no_upward_imports():
  """No module imports a part of a higher layer (so the parts' import graph has no cycle)."""
  upward = []
  for rel, tree in _modules():
    part = _part(rel)
    if part == "__init__":  # the package root re-exports the public API from every part
      continue
    for other in _imported_parts(tree):
      if other != part and other in LAYER and LAYER[other] > LAYER[part]:
        upward.append(f"{rel} imports {other}")
  assert not upward, "\n".join(upward)


def test_the_check_sees_an_upward_import():
  tree = ast.parse("def f():\n  from ppguide_jax.pipeline import adapters\n")
  assert _imported_parts(tree) == {"pipeline"} and LAYER["pipeline"] > LAYER["rollout"]
  assert _imported_parts(ast.parse("from ppguide_jax import config as c")) == {"config"}


@pytest.mark.parametrize("limit", [MAX_FUNCTION_LINES])
def test_functions_fit_on_a_screen(limit):
  long = []
  for rel, tree in _modules():
    for node in ast.walk(tree):
      if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
        n = node.end_lineno - node.lineno + 1
        if n > limit:
          long.append(f"{rel}:{node.lineno} {node.name} ({n} lines)")
  assert not long, "\n".join(long)


# Grid cells and evaluator keys are named records (evaluate.Cells, evaluate.EvaluatorKey), read by
# field name: a column index or a key position says nothing of what it reads.
_POSITIONAL_READS = (
    re.compile(r"\bcells\[[^\]]*\]"),  # cells[:, j], cells[best]
    re.compile(r"method_cells\([^()]*\)\["),  # method_cells(cfg, m)[i]
    re.compile(r"\b(ek|key)\[\d\]"),  # ek[0] .. ek[4]
    re.compile(r",[^=\n]*=\s*(\w+\.)?(evaluator_key|method_cells)\("),  # a, b, ... = evaluator_key(...)
)
_REPO = os.path.dirname(ROOT)


def _sources():
  for top in ("ppguide_jax", "experiments", "benchmarks", "tests"):
    for d, _, files in os.walk(os.path.join(_REPO, top)):
      for f in files:
        path = os.path.join(d, f)
        if f.endswith(".py") and path != os.path.abspath(__file__):
          yield os.path.relpath(path, _REPO), open(path).read()


def test_cells_and_evaluator_keys_are_read_by_name():
  from ppguide_jax import evaluate
  hits = [f"{rel}:{text.count(chr(10), 0, m.start()) + 1}: {m.group(0)}" for rel, text in _sources()
          for pattern in _POSITIONAL_READS for m in pattern.finditer(text)]
  assert not hits, "positional reads of grid cells or evaluator keys:\n" + "\n".join(hits)
  # Neither record is a tuple or an array: a positional read would fail, not read the wrong column.
  for record in (evaluate.Cells, evaluate.EvaluatorKey, evaluate.Cell):
    assert not hasattr(record, "__getitem__") and not hasattr(record, "__iter__"), record
  assert _POSITIONAL_READS[0].search("zi, z = cells[best]") and _POSITIONAL_READS[2].search("ek[3]")
  assert _POSITIONAL_READS[3].search("_, family, guide, cands, _ = evaluate.evaluator_key(cfg, m)")


# "Chunk" is an action chunk (T_p actions). A set of evaluation items or of branch states run by one
# compiled call is a batch; only the two config fields that the stage fingerprints fix keep the old
# word (eval.chunk, branches.chunk), documented as batches.
_BATCH_AS_CHUNK = re.compile(r"\bChunkStore\b|\bchunk_store\b|\b_run_chunks\b|pipeline\.chunks\b"
                             r"|from ppguide_jax\.pipeline import [^\n]*\bchunks\b|unit=\"chunk\"")


def test_a_batch_is_not_called_a_chunk():
  hits = [f"{rel}:{text.count(chr(10), 0, m.start()) + 1}: {m.group(0)}" for rel, text in _sources()
          for m in _BATCH_AS_CHUNK.finditer(text)]
  assert not hits, "a batch named as an action chunk:\n" + "\n".join(hits)
  assert _BATCH_AS_CHUNK.search("from ppguide_jax.pipeline import artifacts, chunks")
  assert not os.path.exists(os.path.join(_REPO, "ppguide_jax", "pipeline", "chunks.py"))


# Outside ppguide_jax/pipeline, the pipeline is used through its package (run, partial_report,
# STAGES), its public module for experiments (api) and the command line's one-line errors.
_PIPELINE_PUBLIC = {"ppguide_jax.pipeline", "ppguide_jax.pipeline.api", "ppguide_jax.pipeline.errors"}


def _pipeline_imports(tree) -> set:
  names = set()
  for node in ast.walk(tree):
    if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
      if node.module == "ppguide_jax.pipeline":
        names.update(f"ppguide_jax.pipeline.{a.name}" for a in node.names
                     if a.name not in ("PipelineError", "STAGES", "partial_report", "run"))
      elif node.module.startswith("ppguide_jax.pipeline"):
        names.add(node.module)
    elif isinstance(node, ast.Import):
      names.update(a.name for a in node.names if a.name.startswith("ppguide_jax.pipeline"))
  return names - _PIPELINE_PUBLIC


def test_experiments_and_benchmarks_use_the_pipelines_public_module():
  """experiments/, benchmarks/ and the tests' helpers import no internal module of the pipeline
  (adapters, artifacts, chunks, workdir, a stage): ppguide_jax.pipeline.api re-exports what they use."""
  internal = []
  for top in ("experiments", "benchmarks", os.path.join("tests", "helpers")):
    for d, _, files in os.walk(os.path.join(_REPO, top)):
      for f in files:
        if f.endswith(".py"):
          path = os.path.join(d, f)
          for name in sorted(_pipeline_imports(ast.parse(open(path).read(), path))):
            internal.append(f"{os.path.relpath(path, _REPO)} imports {name}")
  assert not internal, "\n".join(internal)
  assert _pipeline_imports(ast.parse("from ppguide_jax.pipeline import adapters, run")) == {"ppguide_jax.pipeline.adapters"}
  assert not _pipeline_imports(ast.parse("from ppguide_jax.pipeline import api\nimport ppguide_jax.pipeline.errors"))


REPO = os.path.dirname(ROOT)  # the repository (ROOT is the package)
_DOCS = ("README.md", "benchmarks/README.md", "docs/*.md")
_PATH_PREFIXES = ("ppguide_jax/", "benchmarks/", "experiments/", "configs/", "tests/", "docs/", "results/", "tools/")
_MODULES = ("evaluate", "pipeline", "rollout", "mil", "guidance", "diffusion", "envs", "analysis", "data", "config",
            "sections", "settings", "table", "report", "checkpoint")


def _doc_pages():
  """The pages whose names are checked (at least the README and the docs folder)."""
  import glob
  pages = [p for pattern in _DOCS for p in sorted(glob.glob(os.path.join(REPO, pattern)))]
  assert len(pages) >= 5, pages
  return pages


def test_docs_name_files_that_exist():
  """Every repository path a page names in backticks or links to exists (placeholders skipped)."""
  import re
  missing = []
  for page in _doc_pages():
    for m in re.finditer(r"`([^`\s]+)`|\]\(([^)\s#]+)", open(page).read()):
      ref = (m.group(1) or m.group(2)).rstrip(".,;:").split(":")[0]
      if m.group(2) and not ref.startswith(("http", "mailto")) and not ref.startswith(_PATH_PREFIXES):
        ref = os.path.relpath(os.path.normpath(os.path.join(os.path.dirname(page), ref)), REPO)
      elif not ref.startswith(_PATH_PREFIXES):
        continue
      if any(c in ref for c in "<>*$={}") or ref.startswith(".."):
        continue
      if not os.path.exists(os.path.join(REPO, ref)):
        missing.append(f"{os.path.relpath(page, REPO)}: {ref}")
  assert not missing, "\n".join(missing)


def test_docs_name_functions_that_exist():
  """Every `module.name` of the library a page names resolves (config fields and file names aside)."""
  import importlib
  import re
  from ppguide_jax.config import base_config
  fields = base_config("square", "full")

  def is_field(name):
    node = fields
    for part in name.removeprefix("config.").split("."):
      if not hasattr(node, "keys") or part not in node:
        return False
      node = node[part]
    return True

  def resolves(name):
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
      try:
        obj = importlib.import_module(".".join(parts[:i]))
      except ImportError:
        continue
      for p in parts[i:]:
        if not hasattr(obj, p):
          return False
        obj = getattr(obj, p)
      return True
    return False

  pattern = re.compile(r"`((?:ppguide_jax\.)?(?:" + "|".join(_MODULES) + r")(?:\.[A-Za-z_][A-Za-z0-9_]*)+)(?:\(|`)")
  missing = []
  for page in _doc_pages():
    for m in pattern.finditer(open(page).read()):
      name = m.group(1)
      if name.rsplit(".", 1)[-1] in ("md", "json", "png", "txt", "npz", "csv", "py") or is_field(name):
        continue
      if not resolves(name if name.startswith("ppguide_jax.") else "ppguide_jax." + name):
        missing.append(f"{os.path.relpath(page, REPO)}: {name}")
  assert not missing, "\n".join(missing)
