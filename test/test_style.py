"""Code style: flake8 (pycodestyle + pyflakes) over the package, tests and benchmarks, as ament_flake8
would check it; the settings are setup.cfg's [flake8] section (max line length 120)."""
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

pytest.importorskip('flake8', reason='flake8 is in requirements-test.txt')


@pytest.mark.linter
def test_flake8_finds_nothing():
    done = subprocess.run([sys.executable, '-m', 'flake8', 'walker_dynamics', 'test', 'bench', 'setup.py'],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, f'flake8 found {len(done.stdout.splitlines())} problems:\n{done.stdout}{done.stderr}'
