"""Regenerate the offline test data (run from the repository root, takes about half a minute):

    python test/data/regenerate.py [--golden-only]

1. ``demo`` plays config/scenarios/demo.yaml through the emulator → CAN driver chain and keeps the
   two wrench topics as test/data/sample_bag (mcap, zstd chunks);
2. ``offline`` runs on that bag with the demo's parameters files and the quasi-static overlay (GOLDEN_PARAMS); every
   GOLDEN_EVERY-th tick of GOLDEN_COLUMNS goes to test/data/sample_golden.csv, which
   test_offline.py compares against.

Regenerate the golden output (``--golden-only``: step 2 alone, the bag kept) after a deliberate
change of the model or the parameters, both after a change of the scenario or of the CAN chain.
"""
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

DATA = Path(__file__).resolve().parent
REPO = DATA.parent.parent
sys.path.insert(0, str(REPO))

from walker_dynamics.tools.demo.demo import DEFAULT_PARAMS  # noqa: E402
from walker_dynamics.tools.offline.offline_run import load_settings, run  # noqa: E402
from walker_dynamics.tools.offline.table_csv import write_csv  # noqa: E402

SAMPLE_PARAMS = [REPO / 'config' / name for name in DEFAULT_PARAMS]
GOLDEN_PARAMS = [*SAMPLE_PARAMS, REPO / 'config' / 'quasi_static.yaml']   # no load transfer: z1 = z2 = 0

GOLDEN_COLUMNS = ('t', 'stamp_ns', 'x', 'y', 'yaw', 'v_forward', 'v_left', 'yaw_rate', 'theta_c',
                  'N1', 'N2', 'N3', 'lambda1', 'lambda2', 'slip_mode')
GOLDEN_EVERY = 5


def main() -> int:
    sample = DATA / 'sample_bag'
    if '--golden-only' not in sys.argv[1:]:
        with tempfile.TemporaryDirectory() as tmp:
            if sample.exists():
                shutil.rmtree(sample)
            subprocess.run([sys.executable, '-m', 'walker_dynamics.tools.demo.demo', '--out', tmp, '--quiet',
                            '--sample-out', str(sample)], cwd=REPO, check=True)
    result = run(sample, load_settings(GOLDEN_PARAMS))
    write_csv(result.table, DATA / 'sample_golden.csv', GOLDEN_COLUMNS, GOLDEN_EVERY)
    print(f'wrote {sample} and {DATA / "sample_golden.csv"} ({len(result.table["t"])} ticks)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
