"""mvg-ros batch: Dask tasks equal sequential run + eval, failures, re-runs, grid, gate, isolation."""

import contextlib
import csv
import io
import json
import shutil
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from mvg_ros import cli
from mvg_ros.bag import batch
from mvg_ros.bag.batch_gate import Tolerance, compare, load_tolerances
from mvg_ros.bag.io import BagWriter, read_messages
from mvg_ros.bag.synth_bag import write_bag
from mvg_ros.core.synth import SynthConfig
from mvg_ros.errors import MvgError, ParameterError

NODES = 'disparity,odometry'
GOOD = ('corridor', 'yard')


def _main(argv):
    """(exit status, stdout) of `mvg-ros ARGV` run in this process."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue()


@pytest.fixture(scope='module')
def corpus(tmp_path_factory):
    """Two tiny synthetic bags, a corrupted one (MCAP cut short) and one with unrelated topics."""
    root = tmp_path_factory.mktemp('corpus')
    write_bag(root / 'corridor', SynthConfig(scene='corridor', frames=12, width=160, height=120, seed=1),
              progress=False)  # fmt: skip
    write_bag(root / 'sub' / 'yard', SynthConfig(scene='yard', frames=12, width=160, height=120, seed=2),
              progress=False)  # fmt: skip
    broken = root / 'broken'
    broken.mkdir()
    shutil.copy(root / 'corridor' / 'metadata.yaml', broken / 'metadata.yaml')
    data = (root / 'corridor' / 'corridor.mcap').read_bytes()
    (broken / 'corridor.mcap').write_bytes(data[: len(data) // 3])
    from std_msgs.msg import String

    with BagWriter(root / 'chatter') as writer:
        for i in range(3):
            writer.write('/chatter', String(data=f'hello {i}'), 1_000_000_000 + i)
    return root


@pytest.fixture(scope='module')
def first_batch(corpus, tmp_path_factory):
    out = tmp_path_factory.mktemp('batch') / 'out'
    rc, text = _main(['batch', corpus, '--out', out, '--nodes', NODES, '--workers', 2, '--no-progress'])
    return out, rc, text


def _rows(out):
    return {r['bag']: r for r in json.loads((out / 'results.json').read_text())['rows']}


def _numeric(section, prefix=''):
    skip = {'tolerance_ms', 'rpe_delta_m', 'essential_min_step_m'}
    return {
        prefix + k: v
        for k, v in section.items()
        if k not in skip
        and not isinstance(v, (bool, str, list, dict))
        and (v is None or isinstance(v, (int, float)))
    }


def test_batch_equals_sequential_run_and_eval(corpus, first_batch, tmp_path):
    out, rc, text = first_batch
    rows = _rows(out)
    assert set(rows) == {'corridor', 'yard', 'broken', 'chatter'}
    for name, bag in (('corridor', corpus / 'corridor'), ('yard', corpus / 'sub' / 'yard')):
        seq = tmp_path / name
        assert _main(['run', bag, '--out', seq, '--nodes', NODES, '--no-progress'])[0] == 0
        expected = {}
        rc1, odom = _main(['eval', seq, '--gt', bag, '--topic', '/stereo/odom', '--json', '--no-progress'])
        rc2, opt = _main(
            ['eval', seq, '--gt', bag, '--topic', '/stereo/odom_optimized', '--json', '--no-progress']
        )
        assert rc1 == rc2 == 0
        odom, opt = json.loads(odom), json.loads(opt)
        for section in ('trajectory', 'essential', 'disparity'):
            expected.update(_numeric(odom[section]))
        expected.update(_numeric(opt['trajectory'], 'optimized_'))
        row = rows[name]
        assert row['status'] == 'ok' and row['error'] == '' and row['wall_s'] > 0
        metrics = {k: v for k, v in row.items() if k not in batch.BASE_COLUMNS}
        assert metrics == expected  # every key, every value to the last digit
        assert {'ate_rmse_m', 'drift_trans_pct', 'bad1_pct', 'optimized_ate_rmse_m'} <= set(metrics)
        assert (out / name / 'default' / 'out' / 'metadata.yaml').is_file()
    # results.csv holds the same numbers (shortest repr, reads back exactly)
    with (out / 'results.csv').open() as fh:
        reader = csv.DictReader(fh)
        assert reader.fieldnames[:5] == list(batch.BASE_COLUMNS)
        by_bag = {r['bag']: r for r in reader}
    for name in GOOD:
        for key, value in rows[name].items():
            if isinstance(value, float):
                assert float(by_bag[name][key]) == value, key
            elif value is None:
                assert by_bag[name][key] == 'nan'
    html = (out / 'index.html').read_text()
    assert 'class="sortable"' in html and '<svg' in html and 'id="m-ate_rmse_m"' in html


def test_failing_bags_are_reported_and_the_rest_finish(first_batch):
    out, rc, text = first_batch
    rows = _rows(out)
    assert rc == 1  # a task failed (no baseline): non-zero, after every other task finished
    assert [rows[n]['status'] for n in GOOD] == ['ok', 'ok']
    broken = rows['broken']
    assert broken['status'] == 'error' and 'broken' in broken['error'] and 'footer' in broken['error']
    assert '\n' not in broken['error']
    chatter = rows['chatter']
    assert chatter['status'] == 'error'
    assert 'nothing to evaluate' in chatter['error'] and 'left/image_rect' in chatter['error']
    assert set(chatter) == set(batch.BASE_COLUMNS)  # no metrics for a failed task
    assert 'error: bag=broken param_set=default:' in text
    assert 'tasks=4 ran=4 skipped=0 ok=2 errors=2 workers=2' in text


def test_rerun_does_no_work(corpus, first_batch):
    out, _, _ = first_batch
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob('result.json')}
    assert len(stamps) == 4
    rows_before = _rows(out)
    rc, text = _main(['batch', corpus, '--out', out, '--nodes', NODES, '--workers', 2, '--no-progress'])
    assert rc == 1  # the same two failures, read back
    assert 'tasks=4 ran=0 skipped=4 ok=2 errors=2 workers=0' in text  # no cluster was even started
    assert {p: p.stat().st_mtime_ns for p in out.rglob('result.json')} == stamps
    assert _rows(out) == rows_before


def test_changed_inputs_and_force_redo(corpus, tmp_path):
    bag = corpus / 'corridor'
    out = tmp_path / 'out'
    args = ['batch', bag, '--out', out, '--nodes', 'disparity', '--workers', 1, '--no-progress']
    assert 'ran=1 skipped=0' in _main(args)[1]
    assert 'ran=1 skipped=0' in _main(args + ['--force'])[1]
    # other nodes: another fingerprint, the task is redone without --force
    args[args.index('disparity')] = 'disparity,odometry'
    rc, text = _main(args)
    assert rc == 0 and 'ran=1 skipped=0' in text and 'ate_rmse_m' in _rows(out)['corridor']


def test_grid_of_2x2_gives_4_rows_per_bag(corpus, tmp_path):
    grid = tmp_path / 'grid.yaml'
    grid.write_text('uniqueness_ratio: [5.0, 60.0]\ncorrelation_window_size: [9, 21]\n')
    out = tmp_path / 'out'
    bags = [corpus / 'corridor', corpus / 'sub' / 'yard']
    rc, text = _main(['batch', *bags, '--out', out, '--nodes', 'disparity', '--grid', grid, '--no-progress'])
    assert rc == 0, text
    rows = json.loads((out / 'results.json').read_text())['rows']
    assert len(rows) == 8
    for name in GOOD:
        mine = [r for r in rows if r['bag'] == name]
        assert sorted(r['param_set'] for r in mine) == sorted(
            f'uniqueness_ratio={u},correlation_window_size={w}' for u in ('5.0', '60.0') for w in (9, 21)
        )
        assert all(r['status'] == 'ok' for r in mine)
        assert len({r['density_pct'] for r in mine}) == 4  # each parameter set reached the node
        for r in mine:
            assert (out / name / r['param_set'] / 'result.json').is_file()
    meta = json.loads((out / 'results.json').read_text())
    assert meta['param_sets']['uniqueness_ratio=60.0,correlation_window_size=21'] == {
        'uniqueness_ratio': 60.0,
        'correlation_window_size': 21,
    }


def test_gate_fails_on_a_better_baseline_and_passes_on_an_equal_one(corpus, first_batch, tmp_path):
    out, _, _ = first_batch
    tol = tmp_path / 'tol.yaml'
    tol.write_text('bad1_pct: 0.5\nate_rmse_m: 10%\ndensity_pct: {tolerance: 0.1}\n')
    run = ['batch', corpus, '--out', out, '--nodes', NODES, '--no-progress', '--tolerance', tol]
    rc, text = _main(run + ['--baseline', out])
    assert rc == 0, text  # equal: passes (the failed bags failed in the baseline too: notes)
    assert 'gate PASSED' in text and 'regressions=0' in text and 'gate note: bag=broken' in text
    better = tmp_path / 'better'
    better.mkdir()
    content = json.loads((out / 'results.json').read_text())
    for row in content['rows']:
        if row['bag'] == 'corridor':
            row['bad1_pct'] -= 0.6  # the baseline was better by more than the tolerance
            row['ate_rmse_m'] *= 0.8
        if row['bag'] == 'yard':
            row['density_pct'] += 0.05  # better, but within the tolerance
    (better / 'results.json').write_text(json.dumps(content))
    rc, text = _main(run + ['--baseline', better])
    assert rc == 1
    lines = [line for line in text.splitlines() if line.startswith('regression:')]
    assert len(lines) == 2, text
    assert any('bag=corridor' in line and 'metric=bad1_pct' in line for line in lines)
    assert any('bag=corridor' in line and 'metric=ate_rmse_m' in line for line in lines)
    assert 'gate FAILED' in text


def test_gate_rules():
    base = [
        {
            'bag': 'a',
            'param_set': 'p',
            'status': 'ok',
            'error': '',
            'm': 1.0,
            'density_pct': 90.0,
            'scale': 1.01,
        }
    ]

    def gate(cur, tols):
        return compare(base, [{'bag': 'a', 'param_set': 'p', 'status': 'ok', 'error': '', **cur}], tols)

    t = {'m': Tolerance(0.1)}
    assert gate({'m': 1.1}, t).passed and not gate({'m': 1.1000001}, t).passed
    assert gate({'m': 0.0}, t).passed  # better
    assert not gate({'m': None}, t).passed  # the value is gone (NaN)
    assert gate({'m': 1.04}, {'m': Tolerance(relative=0.05)}).passed
    assert not gate({'m': 1.06}, {'m': Tolerance(relative=0.05)}).passed
    assert not gate({'density_pct': 89.0}, {'density_pct': Tolerance(0.5, better='higher')}).passed
    assert gate({'scale': 0.995}, {'scale': Tolerance(0.0, better='target', target=1.0)}).passed
    failed = compare(base, [{'bag': 'a', 'param_set': 'p', 'status': 'error', 'error': 'boom'}], t)
    assert [r.metric for r in failed.regressions] == ['status'] and 'boom' in failed.regressions[0].format()
    new = compare(base, [{'bag': 'b', 'param_set': 'p', 'status': 'ok', 'error': ''}], t)
    assert not new.passed and new.compared == 0  # b is new, a is gone: nothing compared is no pass
    assert len(new.notes) == 3 and 'nothing compared' in new.notes[-1]


def test_tolerance_file(tmp_path):
    path = tmp_path / 't.yaml'
    path.write_text(
        'ate_rmse_m: 0.01\ndrift_trans_pct: 5%\ndensity_pct: 1\noptimized_scale: {tolerance: 0.02}\n'
        "m: {tolerance: 2%, better: higher}\n'*': 0\n"
    )
    t = load_tolerances(path)
    assert t['ate_rmse_m'] == Tolerance(0.01)
    assert t['drift_trans_pct'].relative == pytest.approx(0.05)
    assert t['density_pct'].better == 'higher'
    assert t['optimized_scale'].better == 'target' and t['optimized_scale'].target == 1.0
    assert t['m'].better == 'higher' and t['m'].relative == pytest.approx(0.02)
    for text, match in (
        ('ate_rmse_m: -1\n', 'must be a finite number >= 0'),
        ('ate_rmse_m: lots\n', 'not a number >= 0 or a percentage'),
        ('m: {tolerance: 1, better: up}\n', 'expected lower or higher'),
        ('m: {tol: 1}\n', 'unknown keys tol'),
        ('bag: 1\n', 'is a result column'),
        ('[1, 2]\n', 'expected a mapping'),
    ):
        path.write_text(text)
        with pytest.raises(ParameterError, match=match):
            load_tolerances(path)


def test_grid_and_corpus_errors(tmp_path, corpus):
    grid = tmp_path / 'g.yaml'
    for text, match in (
        ('[1, 2]\n', 'expected a mapping'),
        ('a: []\n', 'empty list'),
        ('a: [1, 1]\n', 'lists a value twice'),
        ('"bad name": [1]\n', 'not a ROS parameter name'),
        ('a: [{x: 1}]\n', 'not a ROS parameter value'),
    ):
        grid.write_text(text)
        with pytest.raises(ParameterError, match=match):
            batch.load_grid(grid)
    grid.write_text('a: 3\nb: [x, y]\n')
    sets = batch.param_sets(batch.load_grid(grid))
    assert [s.name for s in sets] == ['a=3,b=x', 'a=3,b=y'] and sets[1].values == {'a': 3, 'b': 'y'}
    assert batch.param_sets(None) == [batch.ParamSet('default', {})]
    with pytest.raises(MvgError, match='no such bag or directory'):
        batch.find_bags([tmp_path / 'nope'])
    (tmp_path / 'empty').mkdir()
    with pytest.raises(MvgError, match='no bag in this directory'):
        batch.find_bags([tmp_path / 'empty'])
    found = batch.find_bags([corpus, corpus / 'corridor'])
    assert [p.name for p in found] == ['broken', 'chatter', 'corridor', 'yard']  # corridor once
    assert batch.bag_names([Path('/x/a/run1'), Path('/x/b/run1'), Path('/x/c.mcap')]) == [
        'a_run1',
        'b_run1',
        'c',
    ]


def test_baseline_needs_tolerance(corpus, tmp_path, capsys):
    assert cli.main(['batch', str(corpus), '--out', str(tmp_path / 'o'), '--baseline', str(tmp_path)]) == 1
    assert '--baseline and --tolerance go together' in capsys.readouterr().err
    tol = tmp_path / 't.yaml'
    tol.write_text('m: 1\n')
    args = [
        'batch',
        str(corpus),
        '--out',
        str(tmp_path / 'o'),
        '--baseline',
        str(tmp_path),
        '--tolerance',
        str(tol),
    ]
    assert cli.main(args) == 1
    assert 'cannot read batch results' in capsys.readouterr().err
    assert not (tmp_path / 'o').exists()  # nothing ran


def test_each_task_runs_isolated_on_loopback(corpus, tmp_path):
    """Every task's graph: its own ROS domain, DDS discovery OFF; the cluster listens on 127.0.0.1 only."""
    import psutil

    bags = [corpus / 'corridor', corpus / 'sub' / 'yard']
    grid = tmp_path / 'g.yaml'
    grid.write_text('uniqueness_ratio: [10.0, 20.0]\n')
    out = tmp_path / 'out'
    tasks = batch.make_tasks(
        batch.find_bags(bags), out, ['disparity', 'batch_probe:IsolationProbe'],
        batch.param_sets(batch.load_grid(grid)),
    )  # fmt: skip
    listening = []
    with batch.open_client(2) as client:
        assert client.scheduler.address.startswith('tcp://127.0.0.1:')
        workers = client.scheduler_info(n_workers=-1)['workers']
        assert len(workers) == 2 and all(w.startswith('tcp://127.0.0.1:') for w in workers)
        procs = [psutil.Process(), *psutil.Process().children(recursive=True)]
        for proc in procs:
            for conn in proc.net_connections(kind='inet'):
                if conn.status == psutil.CONN_LISTEN:
                    listening.append(conn.laddr.ip)
        http = client.run_on_scheduler(
            lambda dask_scheduler: (dask_scheduler.http_server.address, dask_scheduler.http_server.port)
        )
        with pytest.raises(urllib.error.HTTPError, match='404'):  # no dashboard, no info pages
            direct = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # never a proxy
            direct.open(f'http://127.0.0.1:{http[1]}/status', timeout=5)
        futures = client.map(batch.run_task, tasks, pure=False)
        rows = client.gather(futures)
    assert listening and set(listening) == {'127.0.0.1'}
    assert http[0] == '127.0.0.1' and http[1] != 8787
    assert [r['status'] for r in rows] == ['ok'] * 4, rows
    seen = []
    for task in tasks:
        msgs = list(read_messages(Path(task.task_dir) / 'out', ['/stereo/isolation']))
        assert len(msgs) == 1
        from mvg_ros.bag.io import deserialize

        fields = dict(kv.split('=') for kv in deserialize(msgs[0].data, msgs[0].msgtype).data.split())
        assert fields['range'] == 'OFF'
        assert int(fields['domain']) == task.domain_id
        seen.append(int(fields['domain']))
        stored = json.loads((Path(task.task_dir) / 'result.json').read_text())
        assert stored['domain_id'] == task.domain_id
    assert len(set(seen)) == 4 and all(
        batch.DOMAIN_BASE <= d < batch.DOMAIN_BASE + batch.DOMAIN_SPAN for d in seen
    )


def test_dashboard_only_on_loopback(tmp_path):
    with pytest.raises(ParameterError, match='loopback'):
        with batch.open_client(1, dashboard='0.0.0.0:8787'):
            pass


def test_existing_scheduler(corpus, tmp_path, capsys):
    from distributed import LocalCluster

    bag = corpus / 'corridor'
    args = ['batch', bag, '--out', tmp_path / 'o', '--nodes', 'disparity', '--no-progress']
    quiet = {'dashboard': False, 'dashboard_address': '127.0.0.1:0'}  # not the info pages on :8787
    kw = dict(
        n_workers=1, threads_per_worker=1, host='127.0.0.1', dashboard_address=None, scheduler_kwargs=quiet
    )
    with LocalCluster(**kw) as cluster:
        rc, text = _main(args + ['--scheduler', cluster.scheduler_address])
    assert rc == 0 and 'ran=1 skipped=0 ok=1 errors=0 workers=1' in text
    assert _rows(tmp_path / 'o')['corridor']['status'] == 'ok'
    assert cli.main([str(a) for a in args] + ['--scheduler', 'tcp://127.0.0.1:1', '--workers', '2']) == 1
    assert 'not with --scheduler' in capsys.readouterr().err


def test_bench_batch_prints_speedup(capsys):
    from mvg_ros.bench import cli as bench_cli

    argv = ['batch', '--bags', '2', '--frames', '3', '--rounds', '1', '--width', '96', '--height', '72']
    argv += ['--control-s', '0.1']
    assert cli.main(['bench', *argv]) == 0
    out = capsys.readouterr().out
    assert 'speedup=' in out and 'startup_overhead_s=' in out and 'machine_speedup=' in out
    assert 'batch' in bench_cli.BENCHES
