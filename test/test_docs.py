"""``rosdoc2 build --package-path .`` (the tool docs.ros.org builds a package's documentation with) builds every
docs/ page, the README and the Python API with no warning."""
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(importlib.util.find_spec('rosdoc2') is None,
                       reason="rosdoc2 is not installed (pip install 'rosdoc2>=0.2.1,<0.3')"),
]

PROBLEM = re.compile(r'\b(WARNING|ERROR|CRITICAL)\b')
"""A line of Sphinx's or rosdoc2's output that reports a problem."""


@pytest.fixture(scope='module')
def build(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    """(the finished rosdoc2 build, its HTML folder), built outside the repository."""
    work = tmp_path_factory.mktemp('rosdoc2')
    env = dict(os.environ, PATH=f'{Path(sys.executable).parent}{os.pathsep}{os.environ.get("PATH", "")}')
    command = [sys.executable, '-c', 'import sys; from rosdoc2.main import main; sys.exit(main())', 'build',
               '--package-path', str(REPO), '--doc-build-directory', str(work / 'build'),
               '--output-directory', str(work / 'out'), '--cross-reference-directory', str(work / 'xref')]
    done = subprocess.run(command, cwd=work, env=env, capture_output=True, text=True, timeout=600)
    return done, work / 'out' / 'walker_dynamics'


def test_the_docs_build_without_a_warning(build):
    done, _ = build
    output = done.stdout + done.stderr
    assert done.returncode == 0, output[-3000:]
    problems = [line for line in output.splitlines() if PROBLEM.search(line)]
    assert problems == [], f'{len(problems)} warnings:\n' + '\n'.join(problems[:40])


def test_every_docs_page_and_the_readme_are_in_the_html(build):
    _, html = build
    pages = sorted(path.stem for path in (REPO / 'docs').glob('*.md'))
    assert pages and [page for page in pages if not (html / 'docs' / f'{page}.html').is_file()] == []
    index = (html / 'index.html').read_text(encoding='utf-8')
    assert 'Two commands on a fresh machine' in index and 'src="_images/demo_trajectory.png"' in index
    assert (html / '_images' / 'demo_trajectory.png').is_file()
    links = set(re.findall(r'href="(docs/[A-Za-z_]+)\.html', index))
    assert links == {f'docs/{page}' for page in pages}


def test_the_python_api_documents_every_module_with_its_members(build):
    """Every module imports under autodoc (a module that fails to import gives an empty page, no error)."""
    _, html = build
    package = REPO / 'walker_dynamics'
    modules = sorted('.'.join(path.relative_to(REPO).with_suffix('').parts[:-1] if path.name == '__init__.py'
                              else path.relative_to(REPO).with_suffix('').parts) for path in package.rglob('*.py'))
    missing = [name for name in modules if not (html / f'{name}.html').is_file()]
    assert missing == []
    for name, member in (('walker_dynamics.tools.offline.wrench_input', 'wrench_samples'),
                         ('walker_dynamics.tools.offline.ticks', 'Ticks'),
                         ('walker_dynamics.model.terms', 'equations'),
                         ('walker_dynamics.nodes.model_node', 'main')):
        assert f'id="{name}.{member}"' in (html / f'{name}.html').read_text(encoding='utf-8'), (name, member)
