"""PNG plots of an offline run (matplotlib, Agg backend: no display needed).

``trajectory.png``: the walker's path in the odom plane (REP 103: x forward at the start, y left),
coloured by slip mode, heading arrows, the caster wheel's track and the walker's footprint now and
then; with the look-ahead columns (``offline --horizon``) also where the walker would stop if let go
(every STOP_EVERY s) and where a lift was first predicted ahead of each actual lift-off.
``timeline.png``: handle forces, normal forces N1–N3, λ1 and λ2 with their friction limits ±μ_n·N,
and the slip-mode / lift-off bands (with the look-ahead: the predicted-slide and -lift bands too),
on one time axis.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402 (the backend must be chosen first)
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from walker_dynamics.model import WalkerParams  # noqa: E402
from walker_dynamics.model.contacts import (  # noqa: E402
    CASTER_SLIDING_BIT, LATERAL_BITS, LIFT_PREDICTED_BIT, LIFTED_BIT, REAR_SLIDING_BIT, SLIDE_PREDICTED_BIT)
from walker_dynamics.model.frames import footprint, odom_point  # noqa: E402
from walker_dynamics.palette import MODE_COLOURS as PALETTE, mode_name  # noqa: E402
from walker_dynamics.tools.offline.events import lift_off_onsets, warnings_ahead  # noqa: E402

MODE_COLOURS = {bits: PALETTE[mode_name(bits)] for bits in (0, REAR_SLIDING_BIT, CASTER_SLIDING_BIT, LATERAL_BITS)}
"""RGB of the path by its lateral slip bits (``palette``, as the markers)."""
MODE_NAMES = {0: 'rolling', REAR_SLIDING_BIT: 'rear axle sliding',
              CASTER_SLIDING_BIT: 'caster sliding',
              LATERAL_BITS: 'both sliding'}
LIFT_COLOUR = PALETTE['lifted']
SLIDE_BAND = '#ffbb78'
OUTSIDE = {'loc': 'upper left', 'bbox_to_anchor': (1.005, 1.0), 'borderaxespad': 0.0}
STOP_COLOUR = PALETTE['stop']
STOP_EVERY = 0.5
"""s between two stop points drawn on the trajectory."""


def plot_all(table: dict[str, np.ndarray], params: WalkerParams, out_dir: str | Path, *, period: float) -> list[Path]:
    """Write trajectory.png and timeline.png into ``out_dir``; returns their paths."""
    out = Path(out_dir)
    return [plot_trajectory(table, params, out / 'trajectory.png'),
            plot_timeline(table, params, out / 'timeline.png', period=period)]


def _to_odom(table: dict[str, np.ndarray], point) -> tuple[np.ndarray, np.ndarray]:
    """Odom (x, y) in m of the frame-1 ``point`` (x1, y1) in m (constants, or one per row) for every row."""
    theta = table['theta_w']
    a, b = (np.broadcast_to(value, theta.shape).astype(float) for value in point)
    return odom_point(table['x_w'], table['y_w'], np.sin(theta), np.cos(theta), a, b)


def _outline(table: dict[str, np.ndarray], params) -> tuple:
    """``frames.footprint`` of every row: frame-1 caster contact, left and right rear wheel, hinge (m)."""
    theta_c = table['theta_c']
    return footprint(params.L, params.x_c, params.y_c, params.L_c, np.sin(theta_c), np.cos(theta_c))


def plot_trajectory(table: dict[str, np.ndarray], params: WalkerParams, path: Path) -> Path:
    """The path of base_link in odom with heading arrows, caster track and footprints."""
    x, y, yaw, mode = table['x'], table['y'], table['yaw'], table['slip_mode'].astype(int)
    t = table['t']
    lateral = mode & LATERAL_BITS
    fig, ax = plt.subplots(figsize=(9, 7.5), dpi=110)

    caster_x, caster_y = _to_odom(table, _outline(table, params)[0])
    ax.plot(caster_x, caster_y, color='0.55', lw=0.9, ls='--', label='caster wheel track', zorder=1)

    points = np.column_stack((x, y))
    segments = np.stack((points[:-1], points[1:]), axis=1)
    lines = LineCollection(segments, colors=[MODE_COLOURS[m] for m in lateral[1:]], linewidths=2.4,
                           zorder=3)
    ax.add_collection(lines)

    span = max(np.ptp(x), np.ptp(y), 0.5)
    for i in _evenly_along_path(x, y, 6):
        _draw_footprint(ax, table, params, i)
    arrows = _evenly_along_path(x, y, 24)
    ax.quiver(x[arrows], y[arrows], np.cos(yaw[arrows]), np.sin(yaw[arrows]), color='k', alpha=0.8,
              angles='xy', scale_units='xy', scale=1.0 / (0.045 * span), width=0.003, zorder=4)

    onsets = lift_off_onsets(mode)
    if onsets.size:
        ax.scatter(x[onsets], y[onsets], s=90, marker='*', color=LIFT_COLOUR, edgecolor='k',
                   zorder=6, label='wheel lifts off')
    if 'stop_x' in table:
        _draw_lookahead(ax, table)
    ax.scatter([x[0]], [y[0]], s=60, marker='o', color='g', zorder=6, label=f'start (t={t[0]:.1f} s)')
    ax.scatter([x[-1]], [y[-1]], s=60, marker='s', color='k', zorder=6, label=f'end (t={t[-1]:.1f} s)')

    handles, _ = ax.get_legend_handles_labels()
    handles += [Line2D([], [], color=MODE_COLOURS[m], lw=2.4, label=f'path: {MODE_NAMES[m]}')
                for m in sorted(set(lateral.tolist()) | {0})]
    handles += [Line2D([], [], color='k', marker=r'$\rightarrow$', ls='', ms=12, label='heading'),
                Line2D([], [], color='0.3', lw=1.0, label='walker footprint')]
    ax.legend(handles=handles, loc='best', fontsize=8, framealpha=0.9)
    ax.set_aspect('equal', adjustable='datalim')
    ax.autoscale_view()
    ax.grid(True, alpha=0.3)
    ax.set_xlabel('x (m, odom: forward at start)')
    ax.set_ylabel('y (m, odom: left at start)')
    ax.set_title('Walker trajectory (base_link = rear-axle midpoint)')
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _draw_lookahead(ax, table: dict[str, np.ndarray]) -> None:
    """Stop points of the release path every STOP_EVERY s (thin line from where it was predicted), and
    for each lift-off (rear-axle slide) the point where "lift predicted" ("slide predicted") rose before
    it, with the lead time."""
    t, x, y = table['t'], table['x'], table['y']
    made = np.flatnonzero(np.isclose(table['lookahead_t'], t, atol=1e-9))
    shown = made[np.unique(np.floor((t[made] - t[0]) / STOP_EVERY), return_index=True)[1]]
    for i in shown:
        ax.plot([x[i], table['stop_x'][i]], [y[i], table['stop_y'][i]], color=STOP_COLOUR, lw=0.5, alpha=0.6,
                zorder=2)
    ax.scatter(table['stop_x'][shown], table['stop_y'][shown], s=22, marker='x', color=STOP_COLOUR, zorder=5,
               label=f'stop point if let go (every {STOP_EVERY:g} s)')
    for event, warning, name, marker, colour, offset in (
            (LIFTED_BIT, LIFT_PREDICTED_BIT, 'lift', '^', LIFT_COLOUR, (6, -12)),
            (REAR_SLIDING_BIT, SLIDE_PREDICTED_BIT, 'slide', 'v', MODE_COLOURS[REAR_SLIDING_BIT], (6, 6))):
        annotated = -np.inf
        for n, (onset, first) in enumerate(warnings_ahead(table['slip_mode'], event, warning)):
            if first < 0:
                continue
            ax.scatter([x[first]], [y[first]], s=70, marker=marker, color=colour, edgecolor='k', zorder=6,
                       label=f'{name} predicted' if n == 0 else None)
            if t[onset] - annotated > 0.5:             # one label for events close together
                ax.annotate(f'{name} predicted {t[onset] - t[first]:.2f} s ahead', (x[first], y[first]),
                            fontsize=7, xytext=offset, textcoords='offset points')
                annotated = t[onset]


def _evenly_along_path(x: np.ndarray, y: np.ndarray, count: int) -> np.ndarray:
    """Row indices ``count`` equal arc lengths apart (first and last row included)."""
    arc = np.concatenate(([0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))))
    if arc[-1] <= 0.0:
        return np.array([0])
    return np.unique(np.searchsorted(arc, np.linspace(0.0, arc[-1], count)).clip(0, len(x) - 1))


def _draw_footprint(ax, table: dict[str, np.ndarray], params, i: int) -> None:
    """Rear axle with its wheels, frame to the caster hinge and the caster arm at row ``i``."""
    row = {k: table[k][i:i + 1] for k in ('x_w', 'y_w', 'theta_w', 'theta_c')}
    caster, left, right, hinge = (_to_odom(row, point) for point in _outline(row, params))
    xs, ys = zip(left, right, hinge, left)
    ax.plot(np.concatenate(xs), np.concatenate(ys), color='0.3', lw=1.0, zorder=2)
    for wx, wy in (left, right):
        ax.plot(wx, wy, 'o', color='0.2', ms=4, zorder=2)
    (hx, hy), (kx, ky) = hinge, caster
    ax.plot([hx[0], kx[0]], [hy[0], ky[0]], color='0.2', lw=1.6, zorder=2)
    ax.plot(kx, ky, 'o', color='0.2', ms=3, zorder=2)


COMPONENT_COLOURS = {'Fx': '#d62728', 'Fy': '#2ca02c', 'Fz': '#1f77b4',
                     'Tx': '#d62728', 'Ty': '#2ca02c', 'Tz': '#1f77b4'}


def _plot_handle_components(ax, table: dict[str, np.ndarray], components: tuple[str, ...], ylabel: str,
                            lw: float = 1.1) -> None:
    """Both handles' wrench ``components`` (frame 1, as the model used them): left solid, right dashed."""
    for component in components:
        for handle, style in (('left', '-'), ('right', '--')):
            ax.plot(table['t'], table[f'{handle}_{component}'], color=COMPONENT_COLOURS[component], lw=lw,
                    ls=style, label=f'{handle} {component}')
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=7, **OUTSIDE)


def _bands(ax, t: np.ndarray, mask: np.ndarray, colour: str, alpha: float) -> None:
    """Shade the time spans (s) where ``mask`` holds."""
    for start, stop in _runs(mask):
        ax.axvspan(t[start], t[stop - 1], color=colour, alpha=alpha, lw=0)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) index pairs of the True runs of ``mask``."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(int), [0]))))
    return list(zip(edges[0::2], edges[1::2]))


def plot_timeline(table: dict[str, np.ndarray], params: WalkerParams, path: Path, *, period: float) -> Path:
    """Handle forces, N1–N3, λ1/λ2 with ±μ_n·N, and the slip/lift bands over time."""
    t, mode = table['t'], table['slip_mode'].astype(int)
    sliding = (mode & LATERAL_BITS) != 0
    lifted = (mode & LIFTED_BIT) != 0
    fig, axes = plt.subplots(7, 1, figsize=(12.5, 14.5), dpi=100, sharex=True,
                             gridspec_kw={'height_ratios': [2.5, 2, 1.8, 3, 2.5, 2.5, 1.2]})
    push_ax, load_ax, torque_ax, normal_ax, lam1_ax, lam2_ax, mode_ax = axes

    _plot_handle_components(push_ax, table, ('Fx', 'Fy'), 'horizontal handle\nforce (N), frame 1:\nx right, y forward')
    _plot_handle_components(load_ax, table, ('Fz',), 'vertical handle\nforce Fz (N, z up)')
    _plot_handle_components(torque_ax, table, ('Tx', 'Ty', 'Tz'), 'handle torque (N·m)', lw=0.6)

    for name, label, colour in (('N1', 'N1 caster', '#9467bd'), ('N2', 'N2 left rear', '#2ca02c'),
                                ('N3', 'N3 right rear', '#ff7f0e')):
        normal_ax.plot(t, table[name], color=colour, lw=1.3, label=label)
    normal_ax.axhline(0.0, color='k', lw=0.8)
    normal_ax.set_ylabel('normal force (N)')
    normal_ax.legend(fontsize=8, **OUTSIDE)

    rear_limit = params.mu_n * (np.maximum(table['N2'], 0.0) + np.maximum(table['N3'], 0.0))
    caster_limit = params.mu_n * np.maximum(table['N1'], 0.0)
    for ax, name, limit, label in ((lam1_ax, 'lambda1', rear_limit, 'λ1 rear axle (+x1)'),
                                   (lam2_ax, 'lambda2', caster_limit, 'λ2 caster (+y2)')):
        ax.fill_between(t, -limit, limit, color='0.85', lw=0, label='±μ_n·N friction limit')
        ax.plot(t, limit, color='0.4', lw=0.8, ls=':')
        ax.plot(t, -limit, color='0.4', lw=0.8, ls=':')
        ax.plot(t, table[name], color='k', lw=1.2, label=label)
        ax.set_ylabel(f'{label.split()[0]} (N)')
        ax.legend(fontsize=8, **OUTSIDE)

    bands = [(REAR_SLIDING_BIT, 'rear sliding', PALETTE['rear']),
             (CASTER_SLIDING_BIT, 'caster sliding', PALETTE['caster']), (LIFTED_BIT, 'wheel lifted', LIFT_COLOUR)]
    if 'lookahead_t' in table:
        bands += [(SLIDE_PREDICTED_BIT, 'slide predicted', SLIDE_BAND),
                  (LIFT_PREDICTED_BIT, 'lift predicted', '#f7b6d2')]
    top = len(bands) - 1
    for row, (bit, label, colour) in enumerate(bands):
        runs = [(t[a], max(t[b - 1] - t[a], period)) for a, b in _runs((mode & bit) != 0)]
        mode_ax.broken_barh(runs, (top - row - 0.4, 0.8), color=colour)
    mode_ax.set_yticks(list(range(top, -1, -1)), [label for _, label, _ in bands], fontsize=8)
    mode_ax.set_ylim(-0.6, top + 0.6)
    mode_ax.set_xlabel('time (s from the first wrench)')

    for ax in axes[:-1]:
        _bands(ax, t, sliding, SLIDE_BAND, 0.35)
        _bands(ax, t, lifted, LIFT_COLOUR, 0.18)
        ax.grid(True, alpha=0.3)
    mode_ax.grid(True, axis='x', alpha=0.3)
    axes[0].set_title('Walker model over time (shaded: orange = a wheel slides sideways, '
                      'pink = a wheel is lifted)', fontsize=10)
    fig.legend(handles=[Patch(color=SLIDE_BAND, alpha=0.5, label='sliding'),
                        Patch(color=LIFT_COLOUR, alpha=0.3, label='lifted')],
               loc='lower right', fontsize=8)
    fig.align_ylabels(axes)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
