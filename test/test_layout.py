"""The layout's import rules (README, Layout) hold: read from the README's rules table, checked against every import
of every module of the package (ast: module level, inside functions, under TYPE_CHECKING alike).

The README's table is the one statement of the rules; the four rules issue 24 asked for are asserted on their own as
well, so that a change to the table cannot quietly drop one of them."""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / 'vslam_control'
#: rclpy and its client-library interfaces: a module importing one is a ROS adapter, whatever its folder.
ROS_CLIENT = ('rclpy', 'rcl_interfaces')


@dataclass(frozen=True)
class Import:
    module: str          # the importing module, 'method/lie.py'
    target: str          # 'recording/metrics.py', 'errors.py', 'rclpy', 'numpy', ...
    line: int


def _module_path(dotted: str) -> str | None:
    """'vslam_control.method.lie' → 'method/lie.py'; a package → its '__init__.py'; not ours → None."""
    parts = dotted.split('.')
    if parts[0] != 'vslam_control':
        return None
    rel = Path(*parts[1:]) if len(parts) > 1 else Path()
    if (PACKAGE / rel).with_suffix('.py').is_file():
        return rel.with_suffix('.py').as_posix()
    if (PACKAGE / rel / '__init__.py').is_file():
        return (rel / '__init__.py').as_posix()
    return None


def imports_of(rel: str, source: str) -> list[Import]:
    """Every import of one module (``rel`` as 'part/name.py'), resolved to package files or external top names."""
    own = ['vslam_control', *Path(rel).with_suffix('').parts]
    if own[-1] == '__init__':
        own.pop()
    package = own if rel.endswith('__init__.py') else own[:-1]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for a in node.names:
                ours = _module_path(a.name)
                found.append(Import(rel, ours or a.name.split('.')[0], node.lineno))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                dotted = '.'.join(base + ([node.module] if node.module else []))
            else:
                dotted = node.module or ''
            ours = _module_path(dotted)
            if ours is None and not dotted.startswith('vslam_control'):
                found.append(Import(rel, dotted.split('.')[0], node.lineno))
                continue
            for a in node.names:                  # `from pkg import module` imports the module
                sub = _module_path(f'{dotted}.{a.name}')
                found.append(Import(rel, sub or ours or dotted, node.lineno))
    return found


def part_of(rel: str) -> str:
    """'method/lie.py' → 'method'; a top-level module is a part of its own ('errors.py')."""
    return rel.split('/')[0] if '/' in rel else rel


def readme_rules() -> dict[str, set[str]]:
    """The rules table of the README's Layout section: ``| `part/` or `part/module.py` | may import | ... |``.

    A row's first column names a part (``method/``) or a single module (``world/plant.py``, which then has its own
    row instead of its part's); the second lists what it may import besides itself: parts (``errors.py``,
    ``method/``), single modules (``world/plant.py``) and ``rclpy``."""
    text = (ROOT / 'README.md').read_text()
    layout = text.split('\n## Layout', 1)[1].split('\n## ', 1)[0]
    table = layout.split('<!-- import rules -->', 1)[1].split('<!-- /import rules -->', 1)[0]
    rules = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip('|').split('|')]
        if len(cells) < 2 or not cells[0].startswith('`'):
            continue
        who = cells[0].strip('`').rstrip('/')
        rules[who] = {t.rstrip('/') for t in re.findall(r'`([^`]+)`', cells[1])}
    return rules


def violations(found: list[Import], rules: dict[str, set[str]]) -> list[str]:
    out = []
    for imp in found:
        who = imp.module if imp.module in rules else part_of(imp.module)
        if who == '__init__.py':
            continue                              # the package's own docstring module imports nothing of note
        if who not in rules:
            out.append(f'{imp.module}: its part {who!r} has no row in the README rules table')
            continue
        # A part may import itself; a module with a row of its own only what its row says (plus itself).
        allowed = rules[who] | {who}
        if imp.target in ROS_CLIENT:
            ok = 'rclpy' in allowed
        elif imp.target == '__init__.py':
            ok = True                             # the package root: its version, nothing else
        elif '/' in imp.target or imp.target.endswith('.py'):
            ok = imp.target in allowed or part_of(imp.target) in allowed
        else:
            continue                              # a third-party or standard-library module
        if not ok:
            out.append(f'{imp.module}:{imp.line} imports {imp.target}')
    return out


def package_imports() -> list[Import]:
    found = []
    for path in sorted(PACKAGE.rglob('*.py')):
        rel = path.relative_to(PACKAGE).as_posix()
        found += imports_of(rel, path.read_text())
    return found


@pytest.fixture(scope='module')
def found():
    return package_imports()


def test_every_import_follows_the_readme_rules(found):
    assert violations(found, readme_rules()) == []


def test_the_issues_four_rules_are_in_the_table():
    """The method imports nothing of the other parts; only ros/, cli/ and rehearsal/ import rclpy; perception and the
    simulated world never import ros/, cli/ or studies/; only cli/ and rehearsal/ import rehearsal/."""
    rules = readme_rules()
    assert rules['method'] <= {'errors.py'}
    assert {who for who, allowed in rules.items() if 'rclpy' in allowed} <= {'ros', 'cli', 'rehearsal'}
    for who, allowed in rules.items():
        if part_of(who) in ('perception', 'world'):
            assert not allowed & {'ros', 'cli', 'studies'}, who
        if who not in ('cli', 'rehearsal'):
            assert 'rehearsal' not in allowed, who


def test_the_rules_catch_an_added_import():
    """The checker is not vacuous: one added import of each forbidden kind is reported, on its line."""
    rules = readme_rules()
    cases = {
        'method/lie.py': 'from vslam_control.recording.metrics import RunLog',
        'perception/detector.py': 'def f():\n    from vslam_control.ros import observer_node',
        'world/offline_loop.py': 'from vslam_control.studies import study',
        'recording/bag_writer.py': 'import rclpy',
        'scenario/schema.py': 'from ..rehearsal import faults',
        'world/plant.py': 'from vslam_control.scenario.schema import Scenario',
    }
    for rel, code in cases.items():
        assert violations(imports_of(rel, code), rules), (rel, code)
    assert violations(imports_of('cli/run.py', 'from vslam_control.rehearsal import faults'), rules)
    assert not violations(imports_of('rehearsal/faults.py', 'from vslam_control.cli import run'), rules)


def test_every_part_and_module_has_a_row_or_a_part(found):
    rules = readme_rules()
    parts = {part_of(p.relative_to(PACKAGE).as_posix()) for p in PACKAGE.rglob('*.py')} - {'__init__.py'}
    assert parts <= set(rules), parts - set(rules)
    for who in rules:
        target = PACKAGE / who if who.endswith('.py') else PACKAGE / who / '__init__.py'
        assert target.is_file(), f'README rules table names {who}, which does not exist'


def test_each_part_names_its_modules():
    """Each part's __init__ lists its modules in ``__all__`` (its public API), and lists exactly those."""
    for init in sorted(PACKAGE.glob('*/__init__.py')):
        tree = ast.parse(init.read_text())
        assert ast.get_docstring(tree), init
        names = next((ast.literal_eval(n.value) for n in tree.body if isinstance(n, ast.Assign)
                      and any(isinstance(t, ast.Name) and t.id == '__all__' for t in n.targets)), None)
        assert names is not None, f'{init.relative_to(ROOT)} has no __all__'
        modules = {p.stem for p in init.parent.glob('*.py') if p.name != '__init__.py'}
        modules |= {p.parent.name for p in init.parent.glob('*/__init__.py')}
        assert set(names) == modules, (init.relative_to(ROOT), set(names) ^ modules)


def test_module_sizes():
    """At most five modules on the package's top level; none over 700 lines, none over 600 without saying why."""
    top = sorted(p.name for p in PACKAGE.glob('*.py'))
    assert len(top) <= 5, top
    for path in PACKAGE.rglob('*.py'):
        n = len(path.read_text().splitlines())
        assert n <= 700, f'{path.relative_to(ROOT)}: {n} lines'
        if n > 600:
            doc = ast.get_docstring(ast.parse(path.read_text())) or ''
            assert 'over 600 lines' in doc, f'{path.relative_to(ROOT)}: {n} lines and no reason in its docstring'


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan): each holds an import circle."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in list(graph):
        if v not in index:
            visit(v)
    return found


def import_graph(found: list[Import], rules: dict[str, set[str]] | None = None) -> dict[str, set[str]]:
    """Module → modules it imports; with ``rules``, between the rows of the rules table (parts and single modules)."""
    def node(rel: str) -> str:
        return rel if rules is None or rel in rules else part_of(rel)
    graph: dict[str, set[str]] = {}
    for imp in found:
        if imp.target.endswith('.py') and imp.target != '__init__.py':
            a, b = node(imp.module), node(imp.target)
            if a != b:
                graph.setdefault(a, set()).add(b)
    return graph


def test_no_import_circle(found):
    """No circle between modules (lazy imports inside functions count: they only hide a circle), nor between the
    rows of the rules table."""
    assert _cycles(import_graph(found)) == []
    assert _cycles(import_graph(found, readme_rules())) == []
    circle = imports_of('world/plant.py', 'from vslam_control.scenario.components import build_robot')
    assert _cycles(import_graph(found + circle, readme_rules())), 'the circle check misses a circle'
