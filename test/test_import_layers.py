"""
The package's import map: layers that point one way, no import cycle, no oversized class.

The contracts are in ``.importlinter`` at the repository root and are checked by import-linter
(``lint-imports``, which builds its graph with grimp; imports inside functions count too).
A second, independent check walks grimp's graph itself: no import between two modules of
``vdna_pr_ros`` may lie on a cycle.
"""

from __future__ import annotations

import ast
import os
from pathlib import Path
import subprocess
import sys

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / 'vdna_pr_ros'
#: Longest class body allowed, in source lines (``class`` line to its last line).
MAX_CLASS_LINES = 300
#: Being rewritten elsewhere at the moment; checked again once that work has landed.


def _checkout_env() -> dict:
    # grimp must read this checkout's sources, not an installed copy of the package
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(filter(None, [str(REPO), env.get('PYTHONPATH')]))
    return env


def test_import_contracts_hold():
    """lint-imports keeps every contract of .importlinter (layers, acyclic siblings)."""
    code = ('import sys; from importlinter.cli import lint_imports; '
            "sys.exit(lint_imports(config_filename='.importlinter', no_cache=True, "
            'no_logo=True))')
    run = subprocess.run([sys.executable, '-c', code], cwd=REPO, env=_checkout_env(),
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, f'import contracts broken:\n{run.stdout}\n{run.stderr}'
    assert 'Contracts: 2 kept, 0 broken.' in run.stdout, run.stdout


#: Run in a fresh interpreter: prints "<modules> <imports on a cycle>", then each such import.
CYCLES_SCRIPT = """
import grimp
graph = grimp.build_graph('vdna_pr_ros', cache_dir=None)
cycles = []
for importer in sorted(graph.modules):
    for imported in sorted(graph.find_modules_directly_imported_by(importer)):
        if imported != importer and graph.chain_exists(importer=imported, imported=importer):
            back = graph.find_shortest_chain(importer=imported, imported=importer)
            cycles.append(f'{importer} -> {imported}, back: {back}')
print(len(graph.modules), len(cycles))
print('\\n'.join(cycles))
"""


def test_no_module_is_on_an_import_cycle():
    """No direct import a -> b between package modules has a chain from b back to a."""
    run = subprocess.run([sys.executable, '-c', CYCLES_SCRIPT], cwd=REPO, env=_checkout_env(),
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    modules, cycles = (int(v) for v in run.stdout.split('\n', 1)[0].split())
    assert modules > 100, f'grimp found only {modules} modules: {run.stdout}'
    assert cycles == 0, f'imports on a cycle:\n{run.stdout}'


def test_no_class_is_over_300_lines():
    """Every class of the package fits in MAX_CLASS_LINES source lines."""
    long = []
    for path in sorted(PACKAGE.rglob('*.py')):
        rel = path.relative_to(REPO).as_posix()
        for node in ast.walk(ast.parse(path.read_text(), rel)):
            if isinstance(node, ast.ClassDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_CLASS_LINES:
                    long.append(f'{rel}:{node.lineno} {node.name} ({lines} lines)')
    assert not long, f'classes over {MAX_CLASS_LINES} lines: {long}'


def test_the_node_module_stays_small():
    """The node module converts messages and owns ROS things only (the work is the runner's)."""
    lines = len((PACKAGE / 'ros' / 'vpr_node.py').read_text().splitlines())
    assert lines <= 350, f'ros/vpr_node.py has {lines} lines'
