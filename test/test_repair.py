"""`mvg-ros repair`: recordings cut short (kill -9, torn files), damaged chunks and a full disk.

Every count is checked against an independent walk of the MCAP bytes (struct only, no mcap
package): the messages inside the chunks that are complete on disk must all come back, equal to
the messages a finished run writes, in the same order.
"""

import os
import shutil
import signal
import struct
import subprocess

import numpy as np
import pytest
import zstandard
from netns import child_env, netns_tmpfs_command, python_cmd, require_netns, signal_after_line
from sensor_msgs.msg import CameraInfo, Image

from mvg_ros.bag.io import BagWriteError, BagWriter, read_messages
from mvg_ros.bag.repair import MAGIC, repair_bag
from mvg_ros.bag.runner import run_bag
from mvg_ros.cli import main as cli_main
from mvg_ros.errors import BagError

W, H = 320, 240
T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 100_000_000
NODE = 'relay_nodes:InvertNode'


def make_bag(path, n=40, compress=False, seed=0):
    """n 320x240 mono8 images (76.8 kB: a 1 MiB chunk closes after 14) + camera_info on /stereo/left."""
    rng = np.random.default_rng(seed)
    with BagWriter(path, keep_partial=False, compress=compress) as writer:
        for i in range(n):
            stamp = T0_NS + i * PERIOD_NS
            img = Image(height=H, width=W, encoding='mono8', step=W)
            img.header.stamp.sec, img.header.stamp.nanosec = divmod(stamp, 10**9)
            img.header.frame_id = 'stereo_left_optical'
            img.data = rng.integers(0, 256, H * W, dtype=np.uint8).tobytes()
            writer.write('/stereo/left/image_rect', img, stamp)
            writer.write('/stereo/left/camera_info', CameraInfo(width=W, height=H), stamp)
    return path


def messages(path):
    return [(m.topic, m.stamp_ns, m.data) for m in read_messages(path)]


def mcap_of(bag):
    (file,) = bag.glob('*.mcap')
    return file


def complete_chunk_messages(data):
    """Messages inside the chunk records that lie wholly within ``data`` (plain or zstd chunks)."""
    assert data[:8] == MAGIC
    pos, count = 8, 0
    while pos + 9 <= len(data):
        op, length = data[pos], struct.unpack_from('<Q', data, pos + 1)[0]
        end = pos + 9 + length
        if end > len(data):
            break
        if op == 0x06:
            body = pos + 9
            comp_len = struct.unpack_from('<I', data, body + 28)[0]
            compression = data[body + 32 : body + 32 + comp_len]
            inner = data[body + 32 + comp_len + 8 : end]
            if compression == b'zstd':
                inner = zstandard.ZstdDecompressor().decompress(inner)
            records = 0
            while records < len(inner):
                inner_op, inner_len = inner[records], struct.unpack_from('<Q', inner, records + 1)[0]
                count += inner_op == 0x05
                records += 9 + inner_len
        pos = end
    return count


def complete_message_records(data):
    """Message records wholly within ``data``, in or out of chunks (uncompressed chunks)."""
    pos, count = 8, 0
    while pos + 9 <= len(data):
        op, length = data[pos], struct.unpack_from('<Q', data, pos + 1)[0]
        if op == 0x06:  # descend: the chunk's records, as far as the bytes go
            body = pos + 9
            records = body + 32 + struct.unpack_from('<I', data, body + 28)[0] + 8
            inner_end = min(pos + 9 + length, len(data))
            while records + 9 <= inner_end:
                inner_op, inner_len = data[records], struct.unpack_from('<Q', data, records + 1)[0]
                if records + 9 + inner_len > inner_end:
                    break
                count += inner_op == 0x05
                records += 9 + inner_len
        elif op == 0x05 and pos + 9 + length <= len(data):
            count += 1
        pos += 9 + length
    return count


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    return make_bag(tmp_path_factory.mktemp('repair') / 'in')


def test_intact_bag_round_trips(bag, tmp_path):
    report = repair_bag(bag, tmp_path / 'out')
    assert report.footer and report.chunks == 3 and report.chunks_torn == report.chunks_damaged == 0
    assert messages(tmp_path / 'out') == messages(bag)
    assert (tmp_path / 'out' / 'metadata.yaml').exists()


@pytest.mark.parametrize('compress', [False, True], ids=['plain', 'zstd'])
@pytest.mark.parametrize('fraction', [0.02, 0.31, 0.5, 0.77, 0.999])
def test_torn_file_keeps_every_complete_chunk_and_message(tmp_path, compress, fraction):
    src = make_bag(tmp_path / 'src', compress=compress)
    whole = mcap_of(src).read_bytes()
    cut = tmp_path / 'cut'
    cut.mkdir()
    data = whole[: int(len(whole) * fraction)]
    (cut / 'cut.mcap').write_bytes(data)  # no metadata.yaml, no footer, a torn last record
    try:
        report = repair_bag(cut, tmp_path / 'out')
    except BagError as exc:  # only when the cut falls inside the first message
        assert 'no intact message found' in str(exc)
        assert (complete_chunk_messages(data) if compress else complete_message_records(data)) == 0
        assert not (tmp_path / 'out').exists()
        return
    got = messages(tmp_path / 'out')
    assert got == messages(src)[: len(got)]  # every message intact and in order
    assert not report.footer
    assert len(got) >= complete_chunk_messages(data)
    if not compress:
        assert len(got) == complete_message_records(data)  # the torn chunk's complete records too
    assert report.chunks_torn <= 1


def test_mcap_file_itself_and_missing_metadata(bag, tmp_path):
    copy = tmp_path / 'rec'
    shutil.copytree(bag, copy)
    (copy / 'metadata.yaml').unlink()
    repair_bag(copy, tmp_path / 'a')
    repair_bag(mcap_of(bag), tmp_path / 'b')
    assert messages(tmp_path / 'a') == messages(tmp_path / 'b') == messages(bag)


@pytest.mark.parametrize('fill', ['ff', '00', 'random'])
@pytest.mark.parametrize('offset', [100, 1_000_000, 1_050_000, 2_097_000, 3_000_000])
def test_damaged_bytes_lose_only_what_they_touch(bag, tmp_path, fill, offset):
    whole = bytearray(mcap_of(bag).read_bytes())
    noise = {'ff': b'\xff' * 4096, '00': b'\x00' * 4096, 'random': os.urandom(4096)}[fill]
    whole[offset : offset + 4096] = noise
    broken = tmp_path / 'broken'
    broken.mkdir()
    (broken / 'broken.mcap').write_bytes(bytes(whole))
    try:
        report = repair_bag(broken, tmp_path / 'out')
    except BagError as exc:  # only if nothing at all is readable
        assert 'no intact message' in str(exc) or 'not an MCAP' in str(exc)
        assert offset < 4096
        return
    original = messages(bag)
    got = messages(tmp_path / 'out')
    changed = [m for m in got if m not in original]
    assert len(changed) <= 1  # pixels overwritten in place decode fine and cannot be told apart
    assert len(got) >= len(original) - 2 * 28  # at most the two chunks (14 images + 14 infos) it touches
    assert report.total == len(got)


def test_not_an_mcap_and_sqlite(tmp_path):
    (tmp_path / 'x.mcap').write_bytes(b'hello world' * 10)
    with pytest.raises(BagError, match='not an MCAP file'):
        repair_bag(tmp_path / 'x.mcap', tmp_path / 'o')
    with pytest.raises(BagError, match='no such bag'):
        repair_bag(tmp_path / 'absent', tmp_path / 'o')
    BagWriter(tmp_path / 'db', storage='sqlite3', keep_partial=False).__enter__().close()
    with pytest.raises(BagError, match='sqlite3 recording'):
        repair_bag(tmp_path / 'db', tmp_path / 'o')
    assert not (tmp_path / 'o').exists()


def test_output_inside_input_refused(bag, tmp_path, capsys):
    assert cli_main(['repair', str(bag), str(bag / 'sub'), '--no-progress']) == 1
    assert capsys.readouterr().err.count('\n') == 1
    with pytest.raises(BagError, match='is the input'):
        repair_bag(bag, bag)


def test_footerless_bag_tells_to_repair(bag, tmp_path, capsys):
    cut = tmp_path / 'cut'
    cut.mkdir()
    (cut / 'cut.mcap').write_bytes(mcap_of(bag).read_bytes()[:1_500_000])
    for argv in (
        ['info', str(cut)],
        ['run', str(cut), '--out', str(tmp_path / 'o'), '--nodes', NODE, '--no-progress'],
        ['inspect', str(cut), '--out', str(tmp_path / 'r'), '--no-progress'],
        ['eval', str(cut), '--no-progress'],
        ['export', str(cut), '--format', 'tum', '--out', str(tmp_path / 'e.tum')],
        ['info', str(cut / 'cut.mcap')],
    ):
        assert cli_main(argv) == 1, argv
        err = capsys.readouterr().err
        assert err.count('\n') == 1 and 'Traceback' not in err, (argv, err)
        assert 'recording was not finished' in err and 'mvg-ros repair' in err, err
    assert cli_main(['repair', str(cut), str(tmp_path / 'fixed'), '--no-progress']) == 0
    out = capsys.readouterr().out
    assert 'chunks=1 chunks_torn=1' in out
    assert cli_main(['info', str(tmp_path / 'fixed'), '--no-progress']) == 0


def test_kill_9_mid_recording_then_repair_and_overwrite(tmp_path, capsys):
    """`mvg-ros run` killed with SIGKILL: every message of a chunk completed on disk comes back."""
    n = 60
    src = make_bag(tmp_path / 'in', n=n)
    full = run_bag(src, tmp_path / 'full', NODE, progress=False)
    assert full.messages_out == {'/stereo/inverted': n, '/stereo/seen': n}
    params = tmp_path / 'slow.yaml'
    params.write_text('/**:\n  ros__parameters:\n    delay_s: 0.05\n    announce: true\n')
    out = tmp_path / 'out'
    cmd = python_cmd('-m', 'mvg_ros.cli', 'run', str(src), '--out', str(out), '--nodes', NODE)
    cmd += ['--params', str(params), '--no-progress']
    status, _ = signal_after_line(cmd, 'handled 45', signal.SIGKILL)
    assert status == -signal.SIGKILL
    assert not (out / 'metadata.yaml').exists()
    data = mcap_of(out).read_bytes()
    in_chunks = complete_chunk_messages(data)
    assert in_chunks >= 56  # 45 images -> ~3.5 MB of output: >= 2 complete chunks of 14 images + 14 Headers

    assert cli_main(['info', str(out)]) == 1
    assert 'mvg-ros repair' in capsys.readouterr().err
    assert cli_main(['repair', str(out), str(tmp_path / 'fixed'), '--no-progress']) == 0
    print(capsys.readouterr().out)
    got = messages(tmp_path / 'fixed')
    assert len(got) >= in_chunks
    assert got == messages(tmp_path / 'full')[: len(got)]  # the same bytes a finished run records

    # the partial directory can be replaced with --overwrite
    argv = ['run', str(src), '--out', str(out), '--nodes', NODE, '--no-progress', '--overwrite']
    assert cli_main(argv) == 0
    capsys.readouterr()
    assert messages(out) == messages(tmp_path / 'full')


class _FullDisk:
    """A file object whose writes fail with ENOSPC once ``limit`` bytes have been written."""

    def __init__(self, inner, limit):
        self.inner, self.left = inner, limit

    def write(self, data):
        if len(data) > self.left:  # what fits is written, as a real file system does
            self.inner.write(bytes(data[: self.left]))
            self.left = 0
            self.inner.flush()
            raise OSError(28, 'No space left on device')
        self.left -= len(data)
        return self.inner.write(data)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_full_disk_gives_one_line_and_a_bag_readable_up_to_the_failure(tmp_path, monkeypatch, capsys):
    src = make_bag(tmp_path / 'in', n=40)
    run_bag(src, tmp_path / 'full', NODE, progress=False)
    original_open = BagWriter.open

    def open_on_small_disk(self):
        original_open(self)
        if self.path.name == 'out':
            storage = self._writer.storage
            storage.bio = _FullDisk(storage.bio, 2_500_000)

    monkeypatch.setattr(BagWriter, 'open', open_on_small_disk)
    with pytest.raises(BagWriteError, match='No space left on device'):
        run_bag(src, tmp_path / 'out', NODE, progress=False)
    assert cli_main(['run', str(src), '--out', str(tmp_path / 'out'), '--nodes', NODE, '--no-progress',
                     '--overwrite']) == 1  # fmt: skip
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'No space left on device' in err and 'mvg-ros repair' in err, err
    monkeypatch.undo()
    report = repair_bag(tmp_path / 'out', tmp_path / 'fixed')
    got = messages(tmp_path / 'fixed')
    assert report.chunks >= 2 and len(got) >= 56
    assert got == messages(tmp_path / 'full')[: len(got)]


def test_full_tmpfs_in_a_subprocess(tmp_path):
    """A real full disk: `mvg-ros run` onto a 2 MiB tmpfs (private mount and network namespace)."""
    require_netns()
    src = make_bag(tmp_path / 'in', n=40)
    disk = tmp_path / 'disk'
    disk.mkdir()
    out = disk / 'out'
    run = ' '.join(python_cmd('-m', 'mvg_ros.cli', 'run', str(src), '--out', str(out), '--nodes', NODE))
    repair = ' '.join(python_cmd('-m', 'mvg_ros.cli', 'repair', str(out), str(tmp_path / 'fixed')))
    script = f'{run} --no-progress; echo "status=$?"; {repair} --no-progress'
    cmd = netns_tmpfs_command(['sh', '-c', script], disk, '2m')
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=child_env(), check=False)
    if 'mount' in proc.stderr and 'permission' in proc.stderr.lower():
        pytest.skip(f'tmpfs mount not permitted: {proc.stderr.strip()}')
    assert 'status=1' in proc.stdout, proc.stdout + proc.stderr
    err_lines = [line for line in proc.stderr.splitlines() if 'mvg-ros run' in line]
    assert len(err_lines) == 1 and 'No space left on device' in err_lines[0], proc.stderr
    assert 'Traceback' not in proc.stderr
    run_bag(src, tmp_path / 'full', NODE, progress=False)
    got = messages(tmp_path / 'fixed')
    assert len(got) >= 28
    assert got == messages(tmp_path / 'full')[: len(got)]
