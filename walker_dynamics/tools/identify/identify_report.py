"""identify_report: the result of a fit as a parameters overlay (YAML), a Markdown report and plots."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np
import yaml

from walker_dynamics.tools.identify.identify import FitResult, WEAK_EFFECT
from walker_dynamics.tools.identify.identify_residuals import rms


def overlay_yaml(result: FitResult, node_name: str = 'model_node') -> str:
    """The parameters overlay: ``<node_name>: ros__parameters: model: {...}`` with the determined values
    (6 significant digits), for WalkerParams.from_yaml / offline / model_node after the start files."""
    values = {name: float(f'{value:.6g}') for name, value in result.determined.items()}
    skipped = [p.name for p in result.params if p.status == 'undetermined']
    header = '# Walker parameters identified from bags (walker_dynamics identify); load after the start files.\n'
    weak = [p.name for p in result.params if p.status == 'poorly determined']
    if skipped:
        header += f'# Not determined by the bags, left out: {", ".join(skipped)}\n'
    if weak:
        header += f'# Poorly determined (see report.md): {", ".join(weak)}\n'
    if not result.converged:
        header += '# The fit did NOT converge (see report.md)\n'
    return header + yaml.safe_dump({node_name: {'ros__parameters': {'model': values}}}, sort_keys=False)


def report_text(result: FitResult, truth_topic: str, params_files: Sequence[str], segment_s: float) -> str:
    """The fit report, markdown."""
    lines = ['# Walker parameter identification', '',
             f'Start parameters: {" + ".join(map(str, params_files))}; truth topic `{truth_topic}`; segments of '
             f'{segment_s:g} s restarted from the measured state.', '',
             '| bag | truth | samples | segments | duration |',
             '|---|---|---|---|---|']
    for bag in result.bags:
        lines.append(f'| {bag.name} | {bag.truth.msgtype} | {len(bag.truth.t)} | {len(bag.segments)} | '
                     f'{bag.t[-1] - bag.t[0]:.1f} s |')
    verdict = 'converged' if result.converged else '**did NOT converge**'
    lines += ['', f'Fit: {verdict} ({result.message}); {result.evaluations} parameter sets evaluated, '
              f'{result.segment_runs} segment runs of the model.', '',
              '| parameter | start | fitted | ± standard error | relative | ± segment-clustered | effect of 10 % '
              '| verdict |', '|---|---|---|---|---|---|---|---|']
    for p in result.params:
        relative = p.se / abs(p.value) if p.value else math.inf
        lines.append(f'| {p.name} | {p.start:.6g} | {p.value:.6g} | {p.se:.3g} | {relative:.1%} | {p.se_segments:.3g} '
                     f'| {p.effect:.1%} | {p.status} |')
    lines += ['', 'Correlation matrix (NaN: undetermined):', '', '| | ' + ' | '.join(p.name for p in result.params)
              + ' |', '|---' * (len(result.params) + 1) + '|']
    for p, row in zip(result.params, result.correlation):
        lines.append(f'| {p.name} | ' + ' | '.join(f'{v:+.3f}' for v in row) + ' |')
    before, after = rms(result.errors_before), rms(result.errors_after)
    lines += ['', '| RMS error over the segments | before | after |', '|---|---|---|',
              f'| position | {before["position"]:.4f} m | {after["position"]:.4f} m |',
              f'| heading | {math.degrees(before["heading"]):.3f} deg | {math.degrees(after["heading"]):.3f} deg |',
              f'| speed | {before["speed"]:.4f} m/s | {after["speed"]:.4f} m/s |', '']
    notes = result.notes or ['every fitted parameter is determined']
    lines += ['What the bags determine:', ''] + [f'- {note}' for note in notes]
    lines += ['', 'Standard errors: (JᵀJ)⁻¹ scaled by the residual variance assumes independent residuals, but the '
              'errors inside a segment are correlated (open-loop drift), so it is a lower bound; the segment-clustered '
              'one treats each segment as one independent observation. Verdicts use the larger. "Effect of 10 %": '
              'how much a 10 % change of the value changes the residual norm, relative to the misfit left after the '
              f'fit; below {WEAK_EFFECT:.0%} a value is called poorly determined whatever its standard error. Neither '
              'covers a bias from model errors.']
    return '\n'.join(lines) + '\n'


def plot_fit(result: FitResult, out_dir: Path, limit: int = 8) -> list[Path]:
    """One PNG per bag (the first ``limit``): truth vs model paths before and after, errors over time."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    written = []
    for index, bag in enumerate(result.bags[:limit]):
        figure, axes = plt.subplots(2, 2, figsize=(12, 8))
        truth, t = bag.truth, bag.truth.t - bag.truth.t[0]
        axes[0, 0].plot(truth.pose[:, 0], truth.pose[:, 1], 'k-', lw=1.5, label='truth')
        for errors, style, label in ((result.errors_before[index], 'r:', 'model before'),
                                     (result.errors_after[index], 'b-', 'model after')):
            model = truth.pose[:, :2] - errors[:, :2]
            axes[0, 0].plot(model[:, 0], model[:, 1], style, lw=1, label=label)
            axes[0, 1].plot(t, np.hypot(errors[:, 0], errors[:, 1]), style, lw=1, label=label)
            axes[1, 0].plot(t, np.degrees(errors[:, 2]), style, lw=1, label=label)
            axes[1, 1].plot(t, errors[:, 3], style, lw=1, label=label)
        for (_, _, i0, _, _) in bag.segments:
            axes[0, 1].axvline(t[i0], color='0.85', lw=0.5)
        axes[0, 0].set(xlabel='x (m, odom)', ylabel='y (m)', title=f'{bag.name}: path (segments restarted)')
        axes[0, 0].axis('equal')
        axes[0, 1].set(xlabel='t (s)', ylabel='m', title='position error')
        axes[1, 0].set(xlabel='t (s)', ylabel='deg', title='heading error')
        axes[1, 1].set(xlabel='t (s)', ylabel='m/s', title='speed error (v_forward)')
        for axis in axes.flat:
            axis.legend(loc='best', fontsize=8)
            axis.grid(True, alpha=0.3)
        figure.tight_layout()
        path = out_dir / f'fit_{index:02d}_{Path(bag.name).stem}.png'
        figure.savefig(path, dpi=90)
        plt.close(figure)
        written.append(path)
    return written
