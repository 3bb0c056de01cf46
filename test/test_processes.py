"""walker_dynamics.processes: a child never outlives the process that started it (tests and demo)."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from walker_dynamics import processes

REPO = Path(__file__).resolve().parent.parent
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(REPO), os.environ.get('PYTHONPATH')) if p))
SLEEPER = [sys.executable, '-c', 'import time; time.sleep(120)']


def alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        state = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != 'Z'


def wait_until_gone(pid: int, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while alive(pid):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


@pytest.mark.skipif(not sys.platform.startswith('linux'), reason='PR_SET_PDEATHSIG is Linux only')
@pytest.mark.parametrize('how', [signal.SIGKILL, signal.SIGTERM])
def test_a_child_dies_with_its_killed_parent(how):
    parent_code = ('import sys, time; from walker_dynamics import processes; '
                   f'child = processes.start({SLEEPER!r}); print(child.pid, flush=True); time.sleep(120)')
    parent = subprocess.Popen([sys.executable, '-c', parent_code], env=ENV, stdout=subprocess.PIPE, text=True)
    child_pid = None
    try:
        child_pid = int(parent.stdout.readline())
        assert alive(child_pid)
        parent.send_signal(how)  # SIGKILL/SIGTERM: the parent runs no finally block, no atexit
        parent.wait(timeout=10)
        assert wait_until_gone(child_pid), f'child {child_pid} outlived its parent'
    finally:
        parent.kill()
        parent.wait()
        if child_pid is not None and alive(child_pid):
            os.kill(child_pid, signal.SIGKILL)


def test_stop_interrupts_then_kills_a_child_that_ignores_sigint():
    ignoring = [sys.executable, '-c', 'import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); '
                'print("ready", flush=True); time.sleep(120)']
    child = processes.start(ignoring, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == 'ready'
        assert processes.stop(child, timeout=0.5) == -signal.SIGKILL
    finally:
        child.kill()
        child.wait()


CLEAN_CTRL_C = """
import signal, subprocess, sys
from walker_dynamics import processes
signal.signal(signal.SIGINT, signal.SIG_IGN)      # as a shell's background job (or a parent that ignores it)
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
child = processes.start([sys.executable, '-c', 'import sys, time\\ntry:\\n    print("ready", flush=True); '
                         'time.sleep(120)\\nexcept KeyboardInterrupt:\\n    sys.exit(7)'],
                        stdout=subprocess.PIPE, text=True)
try:
    assert child.stdout.readline().strip() == 'ready'
    print(processes.stop(child))
finally:
    child.kill()
    child.wait()
"""


def test_stop_returns_the_exit_code_of_a_clean_ctrl_c():
    """Also from a parent that ignores SIGINT and blocks SIGTERM (exec keeps both): the child still takes
    Ctrl-C. Found in the suite: late in a full run this child sat out the whole grace period until SIGKILL
    (-9), in four full runs (never alone), even started from a fresh interpreter: inherited state."""
    done = subprocess.run([sys.executable, '-c', CLEAN_CTRL_C], env=ENV, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.split() == ['7'], done.stdout + done.stderr
