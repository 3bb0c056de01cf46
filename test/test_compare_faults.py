"""compare and replay as a hostile user drives them: bad arguments are one line and exit 2 before any
work, a check with nothing to compare fails (exit 1) instead of saying "agree", SIGTERM and an
inherited ignored SIGINT end the run with 130 and no child left, a --topics naming nothing plays nothing."""
import signal
import time
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from std_msgs.msg import String

from walker_dynamics.bags import BagReader, BagWriter
from walker_dynamics.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_INVALID
from walker_dynamics.interface.messages import ODOMETRY_TOPIC, WRENCH_TOPICS
from walker_dynamics.processes import stop
from walker_dynamics.tools.live import compare
from walker_dynamics.tools.live.compare_tables import compare_tables

from batch_processes import alive, children

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / 'test' / 'data' / 'sample_bag'


@pytest.fixture(scope='module')
def odd_bags(tmp_path_factory):
    """A bag without wrenches, a reference with model_node's topic but no tick, a short wrench bag."""
    root = tmp_path_factory.mktemp('odd')
    with BagWriter(root / 'chatter', storage='mcap') as bag:
        bag.add_topic('/chatter', String)
        bag.write('/chatter', String(data='hello'), 1_000_000_000)
    with BagWriter(root / 'no_ticks', storage='mcap') as bag:
        bag.add_topic(ODOMETRY_TOPIC, Odometry)
    with BagReader(SAMPLE) as source, BagWriter(root / 'short', storage='mcap') as target:
        for topic in WRENCH_TOPICS.values():
            target.add_topic(topic, WrenchStamped, source.topics[topic].qos)
        for message in source.messages():
            if message.time_ns - source.start_ns < 3e9:
                target.write(message.topic, message.data, message.time_ns)
    (root / 'afile').write_text('not a bag')
    (root / 'full').mkdir()
    (root / 'full' / 'x').write_text('x')
    (root / 'empty').mkdir()
    (root / 'string.yaml').write_text('just a string\n')
    (root / 'bad.yaml').write_text('a: [b\n')
    return root


@pytest.mark.parametrize('args, says', [
    (['--params', str(REPO / 'config' / 'can_driver.yaml')], 'no model_node section'),
    (['--params', '{root}/string.yaml'], 'not a parameters file'),
    (['--params', '{root}/bad.yaml'], 'not valid YAML'),
    (['--reference', '{root}/afile'], '--reference {root}/afile: not a bag'),
    (['--reference', '{root}/full'], '--reference {root}/full: not a bag'),
    (['--record', '{root}/afile'], '--record {root}/afile: exists'),
    (['--record', '{root}/full'], '--record {root}/full: exists'),
    (['--record', '{root}/afile/sub'], '--record {root}/afile'),
    (['--logs', '{root}/afile/sub'], '--logs {root}/afile/sub cannot be created'),
    (['--margin', '1e9'], '--margin 1e+09: the input_delay would be'),
    (['--input-delay', '1e9'], 'input_delay'),
], ids=['can_driver.yaml', 'a string', 'bad YAML', 'reference a file', 'reference a folder', 'record a file',
        'record a full folder', 'record below a file', 'logs below a file', 'margin clamped', 'input delay'])
def test_bad_arguments_are_one_line_and_exit_2_before_any_work(odd_bags, tmp_path, capsys, monkeypatch, args, says):
    """Fault: these were tracebacks (exit 1); --record only failed after the whole live run; --margin 1e9 was
    silently clamped to 40.94 s while --input-delay 1e9 was refused."""
    monkeypatch.setattr(compare, 'record_live', lambda *a, **k: pytest.fail('the live run started'))
    monkeypatch.setattr(compare, 'offline_reference', lambda *a, **k: pytest.fail('the offline run started'))
    code = compare.main([str(SAMPLE), *[arg.format(root=odd_bags) for arg in args]])
    error = capsys.readouterr().err.strip()
    assert code == EXIT_INVALID and len(error.splitlines()) == 1, error
    assert says.format(root=odd_bags) in error


@pytest.mark.parametrize('bag, args, says', [
    ('chatter', [], 'holds no handle wrenches'),
    (str(SAMPLE), ['--reference', str(SAMPLE)], 'holds no ticks of model_node'),
    (str(SAMPLE), ['--reference', '{root}/no_ticks'], 'holds no ticks of model_node'),
], ids=['no wrench topics', 'reference without model outputs', 'reference of zero ticks'])
def test_nothing_to_compare_is_exit_1_with_the_reason_never_agree(odd_bags, capsys, monkeypatch, bag, args, says):
    """Fault: "0 of 0 identical ... compare: agree", exit 0: a regression check that could not fail."""
    monkeypatch.setattr(compare, 'record_live', lambda *a, **k: pytest.fail('the live run started'))
    code = compare.main([str(odd_bags / bag) if bag == 'chatter' else bag, *[a.format(root=odd_bags) for a in args]])
    captured = capsys.readouterr()
    assert code == EXIT_FAILED and 'nothing to compare' in captured.err and says in captured.err
    assert 'agree' not in captured.out


def test_the_reference_of_a_bag_whose_ticks_are_all_held_back_is_nothing_to_compare(odd_bags, capsys, monkeypatch):
    """The offline reference of a 3 s bag with an input_delay past its end has no tick: exit 1, not agree."""
    monkeypatch.setattr(compare, 'record_live', lambda *a, **k: pytest.fail('the live run started'))
    assert compare.main([str(odd_bags / 'short'), '--input-delay', '5']) == EXIT_FAILED
    captured = capsys.readouterr()
    assert 'the reference holds no ticks' in captured.err and 'agree' not in captured.out


def test_a_difference_prints_plain_numbers():
    """Fault: values printed as np.float64(...)."""
    result = compare_tables({1: np.array([1.5, 2.0])}, {1: np.array([1.25, 2.0])}, ('x', 'y'))
    assert 'x live 1.5, reference 1.25' in result.first and 'np.' not in result.first


def test_a_difference_at_a_rate_above_1_says_the_replay_may_have_outrun_the_live_chain():
    """Fault: at --rate 100 compare said DIFFER while its live line read "0 dropped, 0 late" with 394 of 2358
    wrenches received: the cause was not said."""
    assert compare.verdict(True, 100.0) == 'compare: agree'
    assert compare.verdict(False, 1.0) == 'compare: DIFFER'
    assert 'at --rate 100 the replay may outrun the live chain' in compare.verdict(False, 100.0)
    assert compare.verdict(False, 1e9).startswith('compare: DIFFER (at --rate 1e+09 ')


def compare_process(args: list[str], **popen) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, '-m', 'walker_dynamics.tools.live.compare', str(SAMPLE), *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)


def ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # as a shell starts a background job


@pytest.mark.ros
@pytest.mark.parametrize('signum, popen', [(signal.SIGTERM, {}), (signal.SIGINT, {'preexec_fn': ignore_sigint})],
                         ids=['SIGTERM', 'SIGINT inherited as ignored'])
def test_sigterm_or_an_ignored_sigint_mid_run_exits_130_and_leaves_no_child(tmp_path, signum, popen):
    """Fault: an ExternalShutdownException traceback, exit 1 (5 of 5)."""
    process = compare_process(['--logs', str(tmp_path)], **popen)
    try:
        assert process.stdout.readline().startswith('compare: ')       # the live run starts next
        started = []
        while len(started) < 2 and process.poll() is None:              # model_node, then replay
            started = sorted(set(started) | set(children(process.pid)))
            time.sleep(0.05)
        process.send_signal(signum)
        printed, error = process.communicate(timeout=120)
    finally:
        stop(process)
    assert process.returncode == EXIT_INTERRUPTED and 'interrupted' in error and 'Traceback' not in error, error
    assert 'agree' not in printed and alive(started) == []


@pytest.mark.ros
def test_replay_of_topics_the_bag_lacks_plays_nothing_and_exits_2(tmp_path):
    """Fault: ``replay --topics /nope`` played nothing and exited 0."""
    done = subprocess.run([sys.executable, '-m', 'walker_dynamics.tools.live.replay', str(SAMPLE), '--quiet',
                           '--topics', '/nope', '/nor_this'], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == EXIT_INVALID, done.stderr
    assert '--topics /nope /nor_this: none is in' in done.stderr and WRENCH_TOPICS['left'] in done.stderr
    assert 'Traceback' not in done.stderr


@pytest.mark.ros
def test_replay_exits_130_on_sigterm_as_on_ctrl_c(tmp_path):
    """Fault: replay exited 143 on SIGTERM."""
    process = subprocess.Popen([sys.executable, '-m', 'walker_dynamics.tools.live.replay', str(SAMPLE), '--loop'],
                               cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        assert any('publishing /clock' in line for line in iter(process.stderr.readline, ''))
        process.send_signal(signal.SIGTERM)
        _, error = process.communicate(timeout=60)
    finally:
        stop(process)
    assert process.returncode == EXIT_INTERRUPTED and 'Traceback' not in error, error
