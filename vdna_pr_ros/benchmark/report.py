"""
Benchmark outputs: Markdown tables (paper Tables I-III), a JSON file and the layer plot.

``table.md``: rows = methods, columns = datasets, each R@1 and R@5 (percent, over queries with
a positive; every table states the spec's ``window_rule``, the ground-truth rule of windows),
plus the descriptor size per window (and, when a row runs the node's pipeline,
recall at 100 % precision without and with verification per dataset); ``n/a [k]`` cells
point to the reason under the table. Then the sequence-length study (map/query lengths) and
R@1 per single layer.
``results.json``: kind ``vdna_pr_ros.bench_results`` version 1, the spec, per-dataset inputs
(frames, calibration), and every cell. ``layers_r1.png``: R@1 per single layer and dataset
(paper Fig. 3).
"""

from __future__ import annotations

from dataclasses import asdict
from datetime import datetime, timezone
import json
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from vdna_pr_ros.artefacts import atomic_path
from vdna_pr_ros.benchmark.run import Cell
from vdna_pr_ros.benchmark.spec import BenchSpec, DEFAULT_WINDOW_RULE
from vdna_pr_ros.config import config_to_dict

BENCH_KIND = 'vdna_pr_ros.bench_results'
BENCH_VERSION = 1


class _Notes:
    """Numbered footnotes for n/a cells (one number per distinct reason)."""

    def __init__(self) -> None:
        self.reasons: list[str] = []

    def cell(self, cell: Cell | None, n: int) -> str:
        if cell is None:
            return '-'
        if cell.status != 'ok':
            if cell.reason not in self.reasons:
                self.reasons.append(cell.reason)
            return f'n/a [{self.reasons.index(cell.reason) + 1}]'
        value = cell.r(n)
        return '-' if value is None else f'{100 * value:.1f}'

    def lines(self) -> list[str]:
        return [f'[{i + 1}] {reason.replace("|", "/")}  ' for i, reason in
                enumerate(self.reasons)]


#: What each window ground-truth rule means, as the tables say it.
RULE_TEXT = {
    'any': 'a map window is a positive of a query window when any of its frames is within the '
           'tolerance of any frame of the query window (the SeqVLAD convention)',
    'last': 'a map window is a positive of a query window when their newest frames are within '
            'the tolerance',
}


def rule_line(results: dict) -> str:
    """Return the line above each table that names the ground-truth rule of its windows."""
    rule = results.get('window_rule', DEFAULT_WINDOW_RULE)
    return f'Ground truth: window_rule `{rule}`: {RULE_TEXT.get(rule, rule)}.'


def _row(cells: list[str]) -> str:
    return '| ' + ' | '.join(cells) + ' |'


def _size(cells: list[Cell]) -> str:
    return next((c.size for c in cells if c.status == 'ok' and c.size), '-')


def main_table(spec: BenchSpec, results: dict) -> list[str]:
    """Table I: methods x datasets, R@1 and R@5, with descriptor sizes."""
    names = list(results['table'])
    notes = _Notes()
    head = ['Method', 'Descriptor size', 'L (map/query)']
    for name in names:
        head += [f'{name} R@1', f'{name} R@5']
    piped = any(m.pipeline != 'plain' for m in spec.methods)
    if piped:
        for name in names:
            head += [f'{name} R@100%P', f'{name} R@100%P verified']
    lines = [rule_line(results), '', _row(head),
             _row(['---'] * 3 + ['---:'] * ((4 if piped else 2) * len(names)))]
    seq_len = spec.config.vdna.seq_len
    for m in spec.methods:
        cells = [results['table'][name].get(m.label) for name in names]
        label = m.label if m.pipeline == 'plain' else f'{m.label} [{m.pipeline}]'
        row = [label.replace('|', '/'), _size([c for c in cells if c]),
               f'{m.map_len or seq_len}/{m.query_len or seq_len}']
        for cell in cells:
            row += [notes.cell(cell, 1), notes.cell(cell, 5)]
        if piped:
            for cell in cells:
                row += [_percent(cell, 'r100p'), _percent(cell, 'r100p_verified')]
        lines.append(_row(row))
    return lines + [''] + notes.lines()


def _percent(cell: Cell | None, key: str) -> str:
    """Return a cell's precision figure in percent, ``-`` where its row did not measure it."""
    value = cell.precision.get(key) if cell is not None and cell.status == 'ok' else None
    return '-' if value is None else f'{100 * value:.1f}'


def sequence_tables(spec: BenchSpec, results: dict) -> list[str]:
    """Tables II-III: R@1 (R@5) per map/query length pair, one table per dataset."""
    lines = []
    for name, rows in results['sequence_study'].items():
        if not rows:
            continue
        notes = _Notes()
        keys = [f'{a}/{b}' for a, b in spec.sequence_lengths]
        lines += [f'### {name}', '', rule_line(results), '', _row(['Method'] + keys),
                  _row(['---'] + ['---:'] * len(keys))]
        for label, cells in rows.items():
            lines.append(_row([label] + [
                notes.cell(cells[k], 1) if cells[k].status != 'ok'
                else f'{notes.cell(cells[k], 1)} ({notes.cell(cells[k], 5)})' for k in keys]))
        lines += [''] + notes.lines() + ['']
    return lines


def layer_table(results: dict) -> list[str]:
    """R@1 per single layer, rows = layers, columns = dataset x method."""
    columns = [(ds, m) for ds, rows in results['layer_study'].items() for m in rows]
    if not columns:
        return []
    notes = _Notes()
    layer_names = results.get('layer_names', [])
    lines = [rule_line(results), '',
             _row(['#', 'Layer'] + [f'{ds} {m} R@1' for ds, m in columns]),
             _row(['---:', '---'] + ['---:'] * len(columns))]
    for i, layer in enumerate(layer_names):
        lines.append(_row([str(i + 1), layer] + [
            notes.cell(results['layer_study'][ds][m][i], 1) for ds, m in columns]))
    return lines + [''] + notes.lines()


def dataset_lines(results: dict) -> list[str]:
    """One line per dataset: sources, frames, tolerance, calibration."""
    lines = []
    for name, info in results['datasets'].items():
        if 'error' in info:
            lines.append(f'- **{name}**: not run: {info["error"]}')
            continue
        lines.append(
            f'- **{name}**: map `{info["map"]}`, queries `{info["query"]}`, '
            f'{info["frames"]} frames each ({info["first_frame"]} .. {info["last_frame"]}), '
            f'positives within +-{info["tolerance"]} frames (window_rule '
            f'`{info.get("window_rule", DEFAULT_WINDOW_RULE)}`); {info["bins"]} bins, calibration '
            f'`{info["calibration_id"]}` ({info["calibration_source"]}); features '
            f'{info["map_features_s"] + info["query_features_s"]:.0f} s')
    return lines


def markdown(spec: BenchSpec, results: dict, command: str = '') -> str:
    """Return the whole text of ``table.md``."""
    cfg = spec.config
    lines = ['# VDNA-PR benchmark', '',
             f'Backbone `{results["backbone_id"]}`, window length '
             f'L = {cfg.vdna.seq_len} unless the row says otherwise. Recall@N in % of the '
             'queries with a positive.', ''] + dataset_lines(results) + [''] \
        + main_table(spec, results)
    seq = sequence_tables(spec, results)
    if seq:
        lines += ['', '## Sequence length (map/query): R@1 (R@5)', ''] + seq
    layers = layer_table(results)
    if layers:
        lines += ['', '## R@1 per single layer (paper Fig. 3: layers_r1.png)', ''] + layers
    if command:
        lines += ['', f'Command: `{command}`  ', f'Total time: {results["total_s"]:.0f} s']
    return '\n'.join(lines) + '\n'


def _cells_to_dict(value):
    if isinstance(value, Cell):
        return asdict(value)
    if isinstance(value, dict):
        return {k: _cells_to_dict(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_cells_to_dict(v) for v in value]
    return value


def results_json(spec: BenchSpec, results: dict, command: str = '') -> dict:
    """Return the JSON document written as ``results.json``."""
    spec_dict = asdict(spec)
    spec_dict['config'] = config_to_dict(spec.config)
    return {'kind': BENCH_KIND, 'schema_version': BENCH_VERSION,
            'created_utc': datetime.now(timezone.utc).isoformat(timespec='seconds'),
            'command': command, 'spec': spec_dict, **_cells_to_dict(results)}


def plot_layers(path: Path, results: dict) -> Path | None:
    """R@1 per single layer, one line per dataset and method (None when no layer study)."""
    series = [(ds, m, cells) for ds, rows in results['layer_study'].items()
              for m, cells in rows.items() if any(c.status == 'ok' for c in cells)]
    if not series:
        return None
    names = results.get('layer_names', [])
    fig = Figure(figsize=(max(6.0, 0.55 * len(names) + 2), 4.6))
    ax = fig.add_subplot()
    x = list(range(1, len(names) + 1))
    for ds, m, cells in series:
        y = [100 * c.r(1) if c.status == 'ok' else float('nan') for c in cells]
        ax.plot(x, y, marker='o', label=f'{ds} ({m})')
    ax.set_xticks(x)
    ax.set_xticklabels([f'{i}: {n}' for i, n in zip(x, names)], rotation=60, ha='right',
                       fontsize=7)
    ax.set_ylabel('R@1 (%)')
    ax.set_title('R@1 per single layer')
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format='png', dpi=110)
    return path


def write_outputs(spec: BenchSpec, results: dict, command: str = '') -> dict[str, Path]:
    """Write table.md, results.json and layers_r1.png under ``spec.out_dir``."""
    out = Path(spec.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {'table': out / 'table.md', 'json': out / 'results.json'}
    with atomic_path(paths['table']) as tmp:
        tmp.write_text(markdown(spec, results, command))
    with atomic_path(paths['json']) as tmp:
        tmp.write_text(json.dumps(results_json(spec, results, command), indent=1,
                                  allow_nan=False) + '\n')
    png = plot_layers(out / 'layers_r1.png', results)
    if png is not None:
        paths['plot'] = png
    return paths
