"""vdna-pr-bench on a tiny real subset of Gardens Point, and the benchmark YAML checks."""

from __future__ import annotations

import json
from pathlib import Path

from conftest import require_shared
import numpy as np
import pytest
import yaml

from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.benchmark.data import prepare_dataset
from vdna_pr_ros.benchmark.report import write_outputs
from vdna_pr_ros.benchmark.run import DatasetBench, run_benchmark
from vdna_pr_ros.benchmark.spec import bench_from_dict, load_bench
from vdna_pr_ros.cli.bench import main
from vdna_pr_ros.config import DescriptorConfig
from vdna_pr_ros.errors import ConfigError


def _config(tmp_path) -> dict:
    gp = require_shared('data', 'gardens_point')
    model = require_shared('models', 'mobilenet_v2_1.0_224.onnx')
    return {
        'cache_dir': str(tmp_path / 'cache'), 'out_dir': str(tmp_path / 'out'), 'top_k': 5,
        'backbone': {'kind': 'onnx', 'weights': str(model), 'batch_size': 6},
        'vdna': {'bins': 16, 'seq_len': 3},
        'datasets': [{'name': 'GP tiny', 'map': str(gp / 'day_right'),
                      'query': str(gp / 'day_left'), 'tolerance': 1, 'start': 40,
                      'stop': 52}],
        'methods': [
            {'label': 'GAP single', 'method': 'gap', 'map_len': 1, 'query_len': 1},
            {'label': 'SeqSLAM', 'method': 'seqslam'},
            {'label': 'SeqVLAD_calib', 'method': 'seqvlad-calib'},
            {'label': 'VDNA quantile', 'method': 'vdna-quantile'},
            {'label': 'VDNA EMD', 'method': 'vdna-emd'},
            {'label': 'EMD limited', 'method': 'vdna-emd', 'max_places': 5},
            {'label': 'VDNA-PR_all', 'method': 'vdna-pr'},
            {'label': 'SeqVLAD two layers', 'method': 'seqvlad-calib', 'selection': '-2:-1'},
            {'label': 'Nonsense', 'method': 'no-such-method'},
            {'label': 'VDNA quantile node', 'method': 'vdna-quantile', 'pipeline': 'verified'},
            {'label': 'SeqSLAM matched', 'method': 'seqslam', 'pipeline': 'matched'},
            {'label': 'VDNA quantile normalised', 'method': 'vdna-quantile',
             'pipeline': 'normalised'},
        ],
        'sequence_study': {'methods': ['VDNA quantile', 'SeqSLAM'],
                           'lengths': [[1, 3], [3, 1], 2]},
        'layer_study': {'methods': ['vdna-quantile']},
    }


def test_bench_cli_on_tiny_gardens_point(tmp_path, capsys):
    path = tmp_path / 'bench.yaml'
    path.write_text(yaml.safe_dump(_config(tmp_path)))
    assert main([str(path)]) == 0
    out = tmp_path / 'out'
    table = (out / 'table.md').read_text()
    assert '| Method | Descriptor size | L (map/query) | GP tiny R@1 | GP tiny R@5 |' in table
    rows = {line.split(' | ')[0][2:]: line for line in
            table.split('## Sequence')[0].splitlines() if line.startswith('| ')}
    assert '| 64 x 1280 | 3/3 |' in rows['SeqVLAD_calib']
    assert '| 9344 x 4 | 3/3 |' in rows['VDNA quantile']
    assert '| 9344 x 16 |' in rows['VDNA EMD'] and '| 1280 | 1/1 |' in rows['GAP single']
    assert '| 3 x 32 x 64 |' in rows['SeqSLAM']
    for label in ('EMD limited', 'VDNA-PR_all', 'SeqVLAD two layers', 'Nonsense'):
        assert 'n/a [' in rows[label]
    # the shipped E takes multiples of 100 bins: at 16 the row is n/a, not quantile numbers
    assert 'limited to 5 map places' in table and 'vdna-pr does not fit these features' in table
    assert "selection '-2:-1' names 2 layers" in table and "unknown method 'no-such" in table
    assert '## Sequence length' in table and '| Method | 1/3 | 3/1 | 2/2 |' in table
    assert '| 11 | Conv_1 |' in table
    # the ground-truth rule stands above every table: main, one sequence table, layers
    assert table.count('Ground truth: window_rule `any`: a map window is a positive') == 3
    assert 'positives within +-1 frames (window_rule `any`)' in table
    assert 'GP tiny' in capsys.readouterr().out
    # the node's pipeline: matching stage and verification, scored by the node's rule
    assert '| GP tiny R@100%P | GP tiny R@100%P verified |' in table
    node_row = rows['VDNA quantile node [verified]'].rstrip(' |').split(' | ')
    assert all(cell.replace('.', '').isdigit() for cell in node_row[-2:]), node_row
    assert rows['VDNA quantile'].endswith('| - | - |')
    assert 'n/a [' in rows['SeqSLAM matched [matched]'] and 'no window descriptors' in table
    normalised = rows['VDNA quantile normalised [normalised]'].rstrip(' |').split(' | ')
    assert normalised[-1] == '-' and normalised[-2].replace('.', '').isdigit(), normalised

    doc = json.loads((out / 'results.json').read_text())
    assert doc['kind'] == 'vdna_pr_ros.bench_results' and doc['schema_version'] == 1
    info = doc['datasets']['GP tiny']
    assert info['frames'] == 12 and info['first_frame'] == 'Image040.jpg'
    assert info['local_layer'] == 'Conv_1' and info['bins'] == 16
    cells = doc['table']['GP tiny']
    assert cells['VDNA EMD']['status'] == 'ok' and cells['VDNA EMD']['map_entries'] == 10
    assert 0.0 <= cells['VDNA EMD']['recall']['1'] <= cells['VDNA EMD']['recall']['5'] <= 1.0
    assert cells['GAP single']['queries'] == 12
    assert cells['Nonsense']['status'] == 'n/a'
    node = cells['VDNA quantile node']['precision']
    assert 0.0 <= node['r100p_verified'] <= node['r100p'] <= 1.0
    # the walks' frames 40-52 overlap: the verifier reads them (numbered from the range's
    # start, as the windows are) and verifies most rank-1s
    assert node['verified_queries'] >= 5 and cells['VDNA quantile']['precision'] == {}
    verified = json.loads((out / 'results' / 'GP_tiny' / 'VDNA_quantile_node.json').read_text())
    assert verified['extra']['verification']['config']['window_pairs'] == 0
    assert len(doc['layer_study']['GP tiny']['vdna-quantile']) == 11
    assert set(doc['sequence_study']['GP tiny']['SeqSLAM']) == {'1/3', '3/1', '2/2'}
    assert (out / 'layers_r1.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    per_method = json.loads((out / 'results' / 'GP_tiny' / 'SeqVLAD_calib.json').read_text())
    assert per_method['kind'] == 'vdna_pr_ros.eval_results'
    assert doc['window_rule'] == 'any' and info['window_rule'] == 'any'
    assert 'any frame of the windows' in json.dumps(per_method)
    caches = sorted(p.name for p in (tmp_path / 'cache' / 'GP_tiny').iterdir())
    assert len(caches) == 3 and caches[0].startswith('calibration-')

    # second run: every traverse comes from the cache, results are identical
    assert main([str(path), '--no-studies', '--out', str(tmp_path / 'again')]) == 0
    again = json.loads((tmp_path / 'again' / 'results.json').read_text())
    assert again['table']['GP tiny']['VDNA quantile']['recall'] == \
        cells['VDNA quantile']['recall']
    assert again['datasets']['GP tiny']['map_features_s'] < info['map_features_s']

    # the shortcuts (sliced all-neuron quantile codes, count-free views) change no number
    spec = load_bench(path)
    run = prepare_dataset(spec, spec.datasets[0], build_backbone(spec.config.backbone))
    bench = DatasetBench(run, 5)
    for cfg in (DescriptorConfig(method='vdna-quantile', selection='-3:-1'),
                DescriptorConfig(method='gap')):
        method = bench.method(cfg)
        fast, slow = bench.rank(method, 3, 2, 5), method.rank(run.map_feats, run.query_feats,
                                                              3, 2, 5)
        np.testing.assert_array_equal(fast[1], slow[1])
        np.testing.assert_allclose(fast[0], slow[0], rtol=1e-4)

    # window_rule 'last' scores the same ranking on the newest frames only: every query has
    # its own place (tolerance 1), and its positives are a subset of the 'any' rule's, so
    # Recall@N cannot be higher, and the per-method results say which rule made them
    cfg = DescriptorConfig(method='vdna-quantile')
    last_out = tmp_path / 'last.json'
    last = DatasetBench(run, 5, window_rule='last').cell(cfg, (3, 3), out=last_out)
    anyr = DatasetBench(run, 5).cell(cfg, (3, 3))
    assert last.status == anyr.status == 'ok' and last.queries == anyr.queries
    assert anyr.recall == cells['VDNA quantile']['recall']
    for n in ('1', '5'):
        assert last.recall[n] <= anyr.recall[n]
    assert 'last frame of the windows' in json.dumps(json.loads(last_out.read_text()))


def test_bench_cli_reports_config_errors(tmp_path, capsys):
    path = tmp_path / 'bad.yaml'
    path.write_text('datasets: []\nmethods: [{label: a, method: gap}]\n')
    assert main([str(path)]) == 2
    assert "'datasets' must be a non-empty list" in capsys.readouterr().err


def _minimal(**extra) -> dict:
    return {'datasets': [{'name': 'd', 'map': 'm', 'query': 'q'}],
            'methods': [{'label': 'a', 'method': 'gap'}], **extra}


def test_bench_spec_validation():
    spec = bench_from_dict(_minimal(vdna={'seq_len': 7}), shared='/data')
    assert spec.config.vdna.seq_len == 7 and spec.datasets[0].tolerance == 1
    assert spec.sequence_lengths[0] == (1, 5)
    spec = bench_from_dict({**_minimal(), 'datasets': [{'name': 'd', 'map': '{shared}/m',
                                                        'query': 'q'}]}, shared='/data')
    assert spec.datasets[0].map == '/data/m'
    with pytest.raises(ConfigError, match=r"methods\[0\]: unknown key\(s\) \['colour'\]"):
        bench_from_dict({**_minimal(), 'methods': [{'label': 'a', 'method': 'gap',
                                                    'colour': 1}]})
    with pytest.raises(ConfigError, match=r"datasets\[0\].tolerance: expected int, got 'x'"):
        bench_from_dict({**_minimal(), 'datasets': [{'name': 'd', 'map': 'm', 'query': 'q',
                                                     'tolerance': 'x'}]})
    with pytest.raises(ConfigError, match=r"duplicate method label\(s\) \['a'\]"):
        bench_from_dict({**_minimal(), 'methods': [{'label': 'a', 'method': 'gap'}] * 2})
    with pytest.raises(ConfigError, match=r"sequence_study.methods \['b'\] are not labels"):
        bench_from_dict(_minimal(sequence_study={'methods': ['b']}))
    with pytest.raises(ConfigError, match=r'\[0, 5\] is not a length'):
        bench_from_dict(_minimal(sequence_study={'lengths': [[0, 5]]}))
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['vdnaa'\]; valid keys: \['cach"):
        bench_from_dict(_minimal(vdnaa={}))
    with pytest.raises(ConfigError, match=r"methods\[0\].pipeline 'fast' is not one of"):
        bench_from_dict({**_minimal(), 'methods': [{'label': 'a', 'method': 'gap',
                                                    'pipeline': 'fast'}]})
    with pytest.raises(ConfigError, match='does not exist'):
        load_bench('/nonexistent/bench.yaml')


def test_bench_window_rule_is_validated():
    assert bench_from_dict(_minimal()).window_rule == 'any'  # vdna-pr-eval's default
    assert bench_from_dict(_minimal(window_rule='last')).window_rule == 'last'
    with pytest.raises(ConfigError, match=r"window_rule 'newest' is not one of \['any', '"):
        bench_from_dict(_minimal(window_rule='newest'))
    with pytest.raises(ConfigError, match=r'window_rule: expected str, got 1'):
        bench_from_dict(_minimal(window_rule=1))


@pytest.mark.parametrize('name', ['shared', 'pipeline', 'encoder'])
def test_every_bench_config_names_its_window_rule(name):
    path = Path(__file__).resolve().parents[1] / 'config' / f'bench_{name}.yaml'
    assert 'window_rule' in yaml.safe_load(path.read_text())  # stated, not defaulted
    assert load_bench(path, shared='/somewhere').window_rule in ('any', 'last')


def test_shared_bench_config_is_valid():
    spec = load_bench(Path(__file__).resolve().parents[1] / 'config' / 'bench_shared.yaml',
                      shared='/somewhere')
    assert [d.name for d in spec.datasets] == ['Gardens Point', 'Nordland']
    assert spec.datasets[1].start == 1904 and spec.datasets[0].tolerance == 2
    assert spec.config.backbone.weights == '/somewhere/models/mobilenet_v2_1.0_224.onnx'
    assert {m.pipeline for m in spec.methods} == {'plain', 'verified'}
    pipeline = load_bench(Path(__file__).resolve().parents[1] / 'config' / 'bench_pipeline.yaml',
                          shared='/somewhere')
    assert [d.name for d in pipeline.datasets] == [d.name for d in spec.datasets]
    assert {m.pipeline for m in pipeline.methods} == {'plain', 'normalised', 'matched',
                                                      'verified'}


def test_dataset_that_cannot_be_read_gives_na_rows(tmp_path):
    spec = bench_from_dict({
        'backbone': {'kind': 'tiny-random'}, 'out_dir': str(tmp_path / 'out'),
        'cache_dir': str(tmp_path / 'cache'),
        'datasets': [{'name': 'gone', 'map': str(tmp_path / 'nope'), 'query': 'q'}],
        'methods': [{'label': 'GAP', 'method': 'gap'}]})
    results = run_benchmark(spec)
    cell = results['table']['gone']['GAP']
    assert cell.status == 'n/a' and 'does not exist' in cell.reason
    paths = write_outputs(spec, results)
    table = paths['table'].read_text()
    assert '- **gone**: not run:' in table and '| GAP | - | 5/5 | n/a [1] | n/a [1] |' in table
