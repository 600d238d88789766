"""No module-level switches in msjax/models or msjax/kernels.

A setting read from a module global when a function is traced is not in
jit's cache key, and flipping it (setattr, a mutated `[False]`) changes
programs behind the caller's back. The CPU form's choices are a
`KernelOptions` argument (msjax/kernels/options.py) instead. These checks
parse the sources: module-level names are bound once and never mutated,
nothing declares `global`, tests and benchmarks set no module's UPPER_CASE
names, and the reference model has no custom gradients or per-platform code.
"""

import ast
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("msjax/models", "msjax/kernels")
MUTATING_METHODS = {"append", "extend", "insert", "pop", "remove", "clear", "update", "setdefault", "add",
                    "discard", "popitem", "__setitem__"}


def _sources(*folders):
  return sorted(path for folder in folders for path in (ROOT / folder).rglob("*.py"))


def _base_name(node):
  """The name at the root of `a`, `a[0]`, `a.b[1].c`, or None."""
  while isinstance(node, (ast.Subscript, ast.Attribute)):
    node = node.value
  return node.id if isinstance(node, ast.Name) else None


def _bound_names(target):
  if isinstance(target, ast.Name):
    return [target.id]
  if isinstance(target, (ast.Tuple, ast.List)):
    return [name for element in target.elts for name in _bound_names(element)]
  return []


def switch_problems(source: str, filename: str = "<source>") -> list[str]:
  """What makes a module's globals switchable: `global` statements, a
  module-level name bound twice, a module-level list or set (a mutable
  cell), or a module-level name mutated anywhere (`_X[0] = ...`,
  `_X.attr = ...`, `_X.append(...)`)."""
  tree = ast.parse(source, filename)
  problems = []
  module_names, bound_at = set(), {}
  for statement in tree.body:
    if isinstance(statement, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
      targets = statement.targets if isinstance(statement, ast.Assign) else [statement.target]
      for target in targets:
        for name in _bound_names(target):
          if name.startswith("__") and name.endswith("__"):  # __all__ and the like: Python's, not settings
            continue
          if name in bound_at or isinstance(statement, ast.AugAssign):
            problems.append(f"{filename}:{statement.lineno}: module-level {name} bound again "
                            f"(first at line {bound_at.get(name, statement.lineno)})")
          bound_at.setdefault(name, statement.lineno)
          module_names.add(name)
      value = statement.value
      if all(name.startswith("__") for target in targets for name in _bound_names(target)):
        continue
      if isinstance(value, (ast.List, ast.Set, ast.ListComp, ast.SetComp)) or (
          isinstance(value, ast.Call) and isinstance(value.func, ast.Name) and value.func.id in ("list", "set")):
        problems.append(f"{filename}:{statement.lineno}: module-level mutable "
                        f"{type(value).__name__.lower()} {', '.join(map(ast.unparse, targets))}")
  for node in ast.walk(tree):
    if isinstance(node, (ast.Global, ast.Nonlocal)):
      problems.append(f"{filename}:{node.lineno}: `{type(node).__name__.lower()} {', '.join(node.names)}`")
    elif isinstance(node, (ast.Assign, ast.AugAssign, ast.AnnAssign, ast.Delete)):
      targets = node.targets if isinstance(node, (ast.Assign, ast.Delete)) else [node.target]
      for target in targets:
        if isinstance(target, (ast.Subscript, ast.Attribute)) and _base_name(target) in module_names:
          problems.append(f"{filename}:{node.lineno}: module-level {_base_name(target)} mutated "
                          f"({ast.unparse(target)})")
    elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
          and node.func.attr in MUTATING_METHODS and isinstance(node.func.value, ast.Name)
          and node.func.value.id in module_names):
      problems.append(f"{filename}:{node.lineno}: module-level {node.func.value.id} mutated "
                      f"({ast.unparse(node.func)})")
  return problems


@pytest.mark.parametrize("source, problem", [
    ("_ON = [False]\n", "module-level mutable list _ON"),
    ("_ON = {'x': 1}\ndef on():\n  _ON['x'] = 2\n", "module-level _ON mutated (_ON['x'])"),
    ("STATE = {}\ndef on():\n  STATE.update(x=1)\n", "module-level STATE mutated (STATE.update)"),
    ("ENABLED = True\nENABLED = False\n", "module-level ENABLED bound again"),
    ("FLAG = 1\ndef on():\n  global FLAG\n  FLAG = 2\n", "`global FLAG`"),
    ("BYTES = 4\nBYTES *= 2\n", "module-level BYTES bound again"),
])
def test_the_checker_finds_each_kind_of_switch(source, problem):
  problems = switch_problems(source)
  assert any(problem in p for p in problems), problems


def test_the_checker_accepts_constants_and_locals():
  source = ("import functools\nLIMIT = 4\nTABLE = {'a': (1, 2)}\n_PAIRS = ((1, 2),)\n"
            "@functools.cache\ndef f(x):\n  out = []\n  out.append(x)\n  d = {}\n  d['k'] = LIMIT\n  return out\n")
  assert switch_problems(source) == []


@pytest.mark.parametrize("path", _sources(*PACKAGES), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_level_switches(path):
  assert switch_problems(path.read_text(), str(path.relative_to(ROOT))) == []


# setattr / monkeypatch.setattr / mock.patch.object of an UPPER_CASE name, or
# `module.NAME = value`: how the old switches were flipped.
_FLIPS = re.compile(r"(?:setattr|mock\.patch\.object)\(\s*[\w.]+\s*,\s*[\"'](_?[A-Z][A-Z0-9_]*)[\"']"
                    r"|^\s*[a-z_][\w]*\.(_?[A-Z][A-Z0-9_]*)\s*=[^=]", re.MULTILINE)


def test_the_flip_pattern_finds_the_old_forms():
  old = ('monkeypatch.setattr(cpu_conv, "WINOGRAD", False)\n'
         'with mock.patch.object(cpu_conv, "ENABLED", False):\n'
         '  cpu_attention.ENABLED = enabled\n')
  assert [a or b for a, b in _FLIPS.findall(old)] == ["WINOGRAD", "ENABLED", "ENABLED"]
  assert not _FLIPS.findall('monkeypatch.setattr(library, "_cpu_has_avx2_fma", lambda: False)\nx.y == Z\n')


@pytest.mark.parametrize("path", _sources("tests", "bench"), ids=lambda p: str(p.relative_to(ROOT)))
def test_tests_and_benchmarks_flip_no_module_setting(path):
  if path.name == pathlib.Path(__file__).name:
    return
  flips = [a or b for a, b in _FLIPS.findall(path.read_text())]
  assert flips == [], f"{path.relative_to(ROOT)} sets module settings {flips}: pass KernelOptions or config"


@pytest.mark.parametrize("path", _sources("msjax/models"), ids=lambda p: str(p.relative_to(ROOT)))
def test_the_reference_model_has_no_custom_gradients_or_platform_code(path):
  text = path.read_text()
  for word in ("custom_vjp", "custom_jvp", "platform_dependent"):
    assert word not in text, f"{path.relative_to(ROOT)} uses {word}"
  # msjax.kernels only inside functions (msjax/models/impl.py): the
  # reference runs with msjax/kernels deleted.
  for statement in ast.parse(text).body:
    if isinstance(statement, (ast.Import, ast.ImportFrom)):
      names = [statement.module or ""] if isinstance(statement, ast.ImportFrom) else [a.name for a in statement.names]
      assert not any(name.startswith("msjax.kernels") for name in names), (
          f"{path.relative_to(ROOT)}:{statement.lineno} imports msjax.kernels at module level")
